# BANet-Full on DIODE All (Indoor+Outdoor) val (Table III of the paper: 35.64 M parameters,
# SILog 29.93, AbsRel 39.28, RMSE 4.73, d25 53.26).
#
#   python training/fit.py --config configs/diode_all_full.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_all_full
base: base/diode.yaml
data:
  scene_type: all
  max_depth_m: 300.0
model:
  variant: full
  max_depth_m: 300.0
train:
  name: diode_all_full
