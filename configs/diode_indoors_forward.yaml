# BANet-Forward on DIODE Indoor val (Table I of the paper: 32.58 M parameters,
# SILog 18.39, AbsRel 35.49, RMSE 1.65, d25 47.53).
#
#   python training/fit.py --config configs/diode_indoors_forward.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_indoors_forward
base: base/diode.yaml
data:
  scene_type: indoors
  max_depth_m: 50.0
model:
  variant: forward
  max_depth_m: 50.0
train:
  name: diode_indoors_forward
