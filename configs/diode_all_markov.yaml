# BANet-Markov on DIODE All (Indoor+Outdoor) val (Table III of the paper: 35.64 M parameters,
# SILog 30.16, AbsRel 40.10, RMSE 4.80, d25 54.04).
#
#   python training/fit.py --config configs/diode_all_markov.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_all_markov
base: base/diode.yaml
data:
  scene_type: all
  max_depth_m: 300.0
model:
  variant: markov
  max_depth_m: 300.0
train:
  name: diode_all_markov
