# BANet-Full on KITTI val (Table IV of the paper: 35.28 M parameters,
# SILog 10.64, AbsRel 8.25, RMSE 3.30, d25 93.75).
#
#   python training/fit.py --config configs/kitti_full.yaml --data-root /data/kitti
#   python training/evaluate.py --run runs/kitti_full
base: base/kitti.yaml
model:
  variant: full
train:
  name: kitti_full
