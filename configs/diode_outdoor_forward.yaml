# BANet-Forward on DIODE Outdoor val (Table II of the paper: 32.58 M parameters,
# SILog 37.59, AbsRel 38.80, RMSE 7.00, d25 58.46).
#
#   python training/fit.py --config configs/diode_outdoor_forward.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_outdoor_forward
base: base/diode.yaml
data:
  scene_type: outdoor
  max_depth_m: 300.0
model:
  variant: forward
  max_depth_m: 300.0
train:
  name: diode_outdoor_forward
