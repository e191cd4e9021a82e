# BANet-Markov on DIODE Outdoor val (Table II of the paper: 35.64 M parameters,
# SILog 37.61, AbsRel 39.86, RMSE 6.97, d25 58.46).
#
#   python training/fit.py --config configs/diode_outdoor_markov.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_outdoor_markov
base: base/diode.yaml
data:
  scene_type: outdoor
  max_depth_m: 300.0
model:
  variant: markov
  max_depth_m: 300.0
train:
  name: diode_outdoor_markov
