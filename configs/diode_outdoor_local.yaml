# BANet-Local on DIODE Outdoor val (Table II of the paper: 35.08 M parameters,
# SILog 36.54, AbsRel 39.23, RMSE 6.78, d25 59.68).
#
#   python training/fit.py --config configs/diode_outdoor_local.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_outdoor_local
base: base/diode.yaml
data:
  scene_type: outdoor
  max_depth_m: 300.0
model:
  variant: local
  max_depth_m: 300.0
train:
  name: diode_outdoor_local
