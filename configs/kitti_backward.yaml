# BANet-Backward on KITTI val (Table IV of the paper: 32.34 M parameters,
# SILog 10.54, AbsRel 7.67, RMSE 3.42, d25 93.57).
#
#   python training/fit.py --config configs/kitti_backward.yaml --data-root /data/kitti
#   python training/evaluate.py --run runs/kitti_backward
base: base/kitti.yaml
model:
  variant: backward
train:
  name: kitti_backward
