# A training run small enough for a CPU: 64x96 synthetic clips, 4 iterations, every parameter
# trainable (there are no pretrained weights to start from offline). Used by the tests:
#   lgu-recon train --data synthetic --config examples/train-cpu.yaml --out ckpt/
# Every key is a field of lgu_recon.train.trainer.TrainConfig; the rest keep upstream's recipe.
trainable: all
steps: 200
batch: 1
lr: 4.0e-4
pct_start: 0.1
iters: 4
restart_prob: 0.0
checkpoint_every: 100
workers: 0
synthetic_seeds: 4
stream:
  fmin: 3.0
  fmax: 40.0
  augment:
    size: [64, 96]
    log2_scale: [0.0, 0.0]
