# pretrain_base_lightglue_head: the OmniGlue base (docs/results/photo_bases.md). Rotary positions
# and LightGlue's head (head: dual_softmax: dual softmax x matchability, not the paper's
# Sinkhorn), so the warm start is LightGlue-ALIKED exactly; then the procedural scenes with the
# quick recipe's camera effects at the fine-tuning lr, validated on posed photos every 100 steps:
#   adapt scenes --out runs/scenes --n 240
#   adapt pretrain --scenes runs/scenes --matcher omniglue --recipe pretrain_base_lightglue_head \
#       --val-photos ../shared/photos --out runs/pretrain/og-ds-scenes
#   adapt pretrain ... --resume --export checkpoints/base/omniglue --which step:400
# Step 0 (LightGlue itself) scores best on the photos and loses on renders; step 400 is the best
# later step on the photos (56.3, 59.1, 59.6, 60.4, 58.2, 60.2 at steps 100..600; 61.7 at 0).
extends: pretrain_scenes_effects

matcher:
  pos_embed: rotary
  head: dual_softmax
