# pretrain_scenes_effects: the procedural scenes (pretrain_base_scenes) with the quick recipe's
# camera effects, at the fine-tuning lr, validated on posed photos every 100 steps and keeping
# the step best on them. The stage of both bases with LightGlue's head
# (pretrain_base_lightglue_head for OmniGlue, pretrain_base_superglue_lightglue_head for
# SuperGlue); pass the photos with --val-photos.
extends: pretrain_base_scenes

data:
  scenes:
    render:
      effects:
        exposure: {prob: 0.5}
        white_balance: {prob: 0.5}
        vignetting: {prob: 0.5}
        defocus: {prob: 0.3}
        motion_blur: {prob: 0.15}
        noise: {prob: 0.7}
        jpeg: {prob: 0.5}

train:
  lr: 3.0e-5                 # a third of the SH stage's: 1e-4 lost the photos within 50 steps
  steps: 600
  val_every: 100
  best_metric: photos_acc_mean
  best_mode: max
  keep_validated: true
