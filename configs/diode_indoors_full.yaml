# BANet-Full on DIODE Indoor val (Table I of the paper: 35.64 M parameters,
# SILog 18.43, AbsRel 34.99, RMSE 1.61, d25 48.48).
#
#   python training/fit.py --config configs/diode_indoors_full.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_indoors_full
base: base/diode.yaml
data:
  scene_type: indoors
  max_depth_m: 50.0
model:
  variant: full
  max_depth_m: 50.0
train:
  name: diode_indoors_full
