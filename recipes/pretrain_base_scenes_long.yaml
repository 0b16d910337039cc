# pretrain_base_scenes_long: a longer 3D stage from the shipped bases (issue 12). Stage 2
# (pretrain_base_scenes) stopped at 600 steps on 116 scenes while its validation F1 still rose,
# and the bases miss the zero-shot Hard targets on YCB; this stage trains on all 232 training
# scenes, adds a 45-60 deg band between Easy and Hard, and validates on twice the pairs of the
# same 8 validation scenes (the first 2 + 2 per scene are stage 2's, pairs are pure per index):
#   adapt pretrain --scenes runs/scenes --matcher omniglue --recipe pretrain_base_scenes_long \
#       --base checkpoints/base/omniglue --out runs/pretrain/omniglue-base-scenes-long
# Nothing of YCB/GSO is used; resumable with --resume (train.steps=N to go on).
extends: pretrain_base_scenes

data:
  scenes:
    train_scenes: null                             # all 232 training scenes
    pairs: {"15,45": 2, "45,60": 1, "60,90": 2}    # -> 1160 training pairs
    val_pairs: {"15,45": 4, "60,90": 4}            # 8 validation scenes -> 64 pairs

train:
  # 2400 were planned. The shipped bases are step 800 of both matchers, chosen on the sweep's
  # tuning objects (docs/results/pretrain_bases.md, stage 3): the scene validation F1 ranks
  # checkpoints differently from YCB. The schedule depends on the step alone.
  steps: 800
  lr: 1.0e-4
  lr_schedule: {type: exp, decay: 0.999, start: 400, warmup: 20}
  val_every: 200
