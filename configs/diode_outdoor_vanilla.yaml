# BANet-Vanilla on DIODE Outdoor val (Table II of the paper: 28.73 M parameters,
# SILog 37.38, AbsRel 39.53, RMSE 6.93, d25 58.95).
#
#   python training/fit.py --config configs/diode_outdoor_vanilla.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_outdoor_vanilla
base: base/diode.yaml
data:
  scene_type: outdoor
  max_depth_m: 300.0
model:
  variant: vanilla
  max_depth_m: 300.0
train:
  name: diode_outdoor_vanilla
