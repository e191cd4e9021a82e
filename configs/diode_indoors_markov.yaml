# BANet-Markov on DIODE Indoor val (Table I of the paper: 35.64 M parameters,
# SILog 18.62, AbsRel 32.58, RMSE 1.61, d25 48.99).
#
#   python training/fit.py --config configs/diode_indoors_markov.yaml --data-root /data/diode
#   python training/evaluate.py --run runs/diode_indoors_markov
base: base/diode.yaml
data:
  scene_type: indoors
  max_depth_m: 50.0
model:
  variant: markov
  max_depth_m: 50.0
train:
  name: diode_indoors_markov
