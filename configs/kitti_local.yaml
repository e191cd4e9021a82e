# BANet-Local on KITTI val (Table IV of the paper: 35.08 M parameters,
# SILog 10.53, AbsRel 9.92, RMSE 3.34, d25 92.36).
#
#   python training/fit.py --config configs/kitti_local.yaml --data-root /data/kitti
#   python training/evaluate.py --run runs/kitti_local
base: base/kitti.yaml
model:
  variant: local
train:
  name: kitti_local
