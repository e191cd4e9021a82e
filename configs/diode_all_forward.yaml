# BANet-Forward on DIODE All (Indoor+Outdoor) val (Table III of the paper: 32.58 M parameters,
# SILog 30.54, AbsRel 39.09, RMSE 4.77, d25 55.17).
#
#   python training/fit.py --config configs/diode_all_forward.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_all_forward
base: base/diode.yaml
data:
  scene_type: all
  max_depth_m: 300.0
model:
  variant: forward
  max_depth_m: 300.0
train:
  name: diode_all_forward
