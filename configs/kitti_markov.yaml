# BANet-Markov on KITTI val (Table IV of the paper: 35.28 M parameters,
# SILog 10.72, AbsRel 8.24, RMSE 3.38, d25 93.19).
#
#   python training/fit.py --config configs/kitti_markov.yaml --data-root /data/kitti
#   python training/evaluate.py --run runs/kitti_markov
base: base/kitti.yaml
model:
  variant: markov
train:
  name: kitti_markov
