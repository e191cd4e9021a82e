# BANet-Backward on DIODE All (Indoor+Outdoor) val (Table III of the paper: 32.58 M parameters,
# SILog 30.28, AbsRel 40.25, RMSE 4.73, d25 54.17).
#
#   python training/fit.py --config configs/diode_all_backward.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_all_backward
base: base/diode.yaml
data:
  scene_type: all
  max_depth_m: 300.0
model:
  variant: backward
  max_depth_m: 300.0
train:
  name: diode_all_backward
