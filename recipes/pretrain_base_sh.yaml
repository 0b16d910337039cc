# pretrain_base_sh: homography stage of the shipped OmniGlue/SuperGlue bases (issue 12): the
# paper's size (9 blocks, 256-d) on the inputs LightGlue-ALIKED sees in fine-tuning (ALIKED-n16,
# 512 keypoints, 640 x 480 views), warm-started from LightGlue-ALIKED's layers (a deviation
# from the paper, adapt/models/warm_start.py), on Debian's photo corpus (`make pretrain-data`):
#   adapt pretrain --images debian --matcher omniglue --recipe pretrain_base_sh \
#       --out runs/pretrain/omniglue-base-sh
# SH100 offsets (the paper's first stage); the 3D stage (pretrain_base_scenes) follows.
extends: pretrain_sh100

data:
  images: debian
  val_images: 3
  test_images: 3
  pairs_per_image: 15        # 27 training photos -> 405 fixed pairs (CPU-sized)
  val_pairs_per_image: 8
  test_pairs_per_image: 30
  homography:
    size: [640, 480]

features:
  extractor: {name: aliked, model: aliked-n16, max_keypoints: 512}

matcher:
  size: paper
  mlp_activation: gelu       # LightGlue's: the copied feed-forward blocks compute what they did

init:
  source: lightglue

train:
  steps: 200                 # the shipped bases (docs/results/pretrain_bases.md)
  batch_size: 2
  lr: 1.0e-4                 # warm start: below the 3e-4 of training from scratch
  lr_schedule: {type: exp, decay: 0.999, start: 200, warmup: 20}
  val_every: 100
  log_every: 20
