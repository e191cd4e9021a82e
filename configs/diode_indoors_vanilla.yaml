# BANet-Vanilla on DIODE Indoor val (Table I of the paper: 28.73 M parameters,
# SILog 18.78, AbsRel 34.36, RMSE 1.61, d25 51.28).
#
#   python training/fit.py --config configs/diode_indoors_vanilla.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_indoors_vanilla
base: base/diode.yaml
data:
  scene_type: indoors
  max_depth_m: 50.0
model:
  variant: vanilla
  max_depth_m: 50.0
train:
  name: diode_indoors_vanilla
