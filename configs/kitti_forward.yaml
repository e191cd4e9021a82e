# BANet-Forward on KITTI val (Table IV of the paper: 32.34 M parameters,
# SILog 10.61, AbsRel 9.02, RMSE 3.54, d25 92.66).
#
#   python training/fit.py --config configs/kitti_forward.yaml --data-root /data/kitti
#   python training/evaluate.py --run runs/kitti_forward
base: base/kitti.yaml
model:
  variant: forward
train:
  name: kitti_forward
