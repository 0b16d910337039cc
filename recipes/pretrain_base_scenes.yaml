# pretrain_base_scenes: the 3D stage of the shipped OmniGlue/SuperGlue bases, in MegaDepth's
# role: rendered pairs of procedural scenes (2-4 shapes textured with Debian photos, in front of
# photo backgrounds; `adapt scenes --out runs/scenes --n 240`) over the Easy..Hard baselines,
# labelled from depth like target-domain pairs. Nothing of YCB/GSO is used. From the SH stage:
#   adapt pretrain --scenes runs/scenes --matcher omniglue --recipe pretrain_base_scenes \
#       --base runs/pretrain/omniglue-base-sh --out runs/pretrain/omniglue-base-scenes
extends: pretrain_base_sh

data:
  source: scenes
  scenes:
    val_scenes: 8
    train_scenes: 116                              # CPU-sized: half of the other 232 scenes
    pairs: {"15,45": 2, "45,60": 0, "60,90": 2}    # -> 464 training pairs
    val_pairs: {"15,45": 2, "60,90": 2}            # 8 validation scenes -> 32 pairs

train:
  steps: 600                 # the shipped bases; validation F1 still rose: continue with
                             # --resume train.steps=N
  lr: 1.0e-4
  lr_schedule: {type: exp, decay: 0.999, start: 500, warmup: 20}
  val_every: 100
