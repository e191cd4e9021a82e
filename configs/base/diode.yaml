# The paper's DIODE recipe (Section IV), shared by configs/diode_<scenes>_<variant>.yaml: each of
# those names this file as its `base` and sets its scene type, depth range, variant and run name.
data:
  dataset: diode
  # Whole 768x1024 frames, half-sampled (zero-padded to the input size).
  crop_size: null
  downsample: 2
  # The paper's only augmentations: horizontal flips and colour jitter.
  flip: true
  brightness: 0.2
  contrast: 0.2
  saturation: 0.2
  hue: 0.02
model:
  backbone: densenet161
  # torchvision's ImageNet DenseNet161, converted once with
  #   python -m banet_tf.weights.convert_torchvision densenet161-8d451a50.pth --out weights/densenet161_imagenet.weights.h5
  backbone_weights: weights/densenet161_imagenet.weights.h5
  input_size: [384, 512]
train:
  # Adam, 50 epochs of batch 32; the learning rate x0.1 on a 10-epoch plateau, down to 1e-5.
  epochs: 50
  batch_size: 32
  learning_rate: 1.0e-4
  min_learning_rate: 1.0e-5
  plateau_patience: 10
  plateau_factor: 0.1
  weight_decay: 0.0
  loss: l1
  val_split: val
