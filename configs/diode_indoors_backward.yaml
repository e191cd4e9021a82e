# BANet-Backward on DIODE Indoor val (Table I of the paper: 32.58 M parameters,
# SILog 18.25, AbsRel 34.19, RMSE 1.62, d25 48.94).
#
#   python training/fit.py --config configs/diode_indoors_backward.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_indoors_backward
base: base/diode.yaml
data:
  scene_type: indoors
  max_depth_m: 50.0
model:
  variant: backward
  max_depth_m: 50.0
train:
  name: diode_indoors_backward
