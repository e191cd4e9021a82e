# BANet-Full on DIODE Outdoor val (Table II of the paper: 35.64 M parameters,
# SILog 37.17, AbsRel 38.50, RMSE 6.94, d25 58.66).
#
#   python training/fit.py --config configs/diode_outdoor_full.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_outdoor_full
base: base/diode.yaml
data:
  scene_type: outdoor
  max_depth_m: 300.0
model:
  variant: full
  max_depth_m: 300.0
train:
  name: diode_outdoor_full
