# BANet-Vanilla on KITTI val (Table IV of the paper: 28.73 M parameters,
# SILog 10.88, AbsRel 7.74, RMSE 3.51, d25 93.49).
#
#   python training/fit.py --config configs/kitti_vanilla.yaml --data-root /data/kitti
#   python training/evaluate.py --run runs/kitti_vanilla
base: base/kitti.yaml
model:
  variant: vanilla
train:
  name: kitti_vanilla
