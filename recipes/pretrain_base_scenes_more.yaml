# pretrain_base_scenes_more: stage 3 beyond its 800 steps, from the shipped bases (issue 12).
# The first stage-3 run's scene F1 of OmniGlue kept rising to step 1600, and fine-tuning the
# shipped OmniGlue gains no resolved Easy cell on YCB; this stage asks whether a base trained
# longer leaves fine-tuning more to gain. Stage 3's optimizer state was not kept, so this is a
# new stage on the same data rather than a resume: a fresh AdamW (a short warmup again) starts
# at the lr stage 3 had reached at its step 800 (1e-4 * 0.999 ** 400 = 6.7e-5) and decays as
# stage 3 would have. Every validated step's weights are kept, because the scene validation F1
# does not rank checkpoints as YCB does: they are judged on the sweep's tuning objects with
# bench/checkpoint_scores.py (docs/results/pretrain_bases.md, "Stage 3 beyond 800 steps"):
#   adapt pretrain --scenes runs/scenes --matcher omniglue --recipe pretrain_base_scenes_more \
#       --base checkpoints/base/omniglue --out runs/pretrain/omniglue-base-scenes-more
# Nothing of YCB/GSO is used; resumable with --resume. Measured (docs/experiments.md): step 600 is the
# best zero-shot OmniGlue on the tuning objects, but its fine-tunes gain nothing over those of
# the shipped base, so the shipped base was kept (pretrain_bases.md).
extends: pretrain_base_scenes_long

train:
  steps: 800
  lr: 6.7e-5
  lr_schedule: {type: exp, decay: 0.999, start: 0, warmup: 20}
  val_every: 200
  keep_validated: true
