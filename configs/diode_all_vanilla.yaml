# BANet-Vanilla on DIODE All (Indoor+Outdoor) val (Table III of the paper: 28.73 M parameters,
# SILog 30.11, AbsRel 39.30, RMSE 4.73, d25 53.76).
#
#   python training/fit.py --config configs/diode_all_vanilla.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_all_vanilla
base: base/diode.yaml
data:
  scene_type: all
  max_depth_m: 300.0
model:
  variant: vanilla
  max_depth_m: 300.0
train:
  name: diode_all_vanilla
