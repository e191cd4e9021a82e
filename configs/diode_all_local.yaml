# BANet-Local on DIODE All (Indoor+Outdoor) val (Table III of the paper: 35.08 M parameters,
# SILog 29.69, AbsRel 37.68, RMSE 4.66, d25 56.08).
#
#   python training/fit.py --config configs/diode_all_local.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_all_local
base: base/diode.yaml
data:
  scene_type: all
  max_depth_m: 300.0
model:
  variant: local
  max_depth_m: 300.0
train:
  name: diode_all_local
