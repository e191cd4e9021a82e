# BANet-Local on DIODE Indoor val (Table I of the paper: 35.08 M parameters,
# SILog 18.83, AbsRel 33.49, RMSE 1.59, d25 49.71).
#
#   python training/fit.py --config configs/diode_indoors_local.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_indoors_local
base: base/diode.yaml
data:
  scene_type: indoors
  max_depth_m: 50.0
model:
  variant: local
  max_depth_m: 50.0
train:
  name: diode_indoors_local
