# BANet-Backward on DIODE Outdoor val (Table II of the paper: 32.58 M parameters,
# SILog 36.89, AbsRel 39.15, RMSE 6.86, d25 57.89).
#
#   python training/fit.py --config configs/diode_outdoor_backward.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_outdoor_backward
base: base/diode.yaml
data:
  scene_type: outdoor
  max_depth_m: 300.0
model:
  variant: backward
  max_depth_m: 300.0
train:
  name: diode_outdoor_backward
