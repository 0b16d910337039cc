# pretrain_base_superglue_lightglue_head: SuperGlue (its keypoint encoder adds positions to the
# descriptors, as the paper's) with LightGlue's head (head: dual_softmax, not the paper's
# Sinkhorn), so the warm start is LightGlue's layers and head on appearance alone (the keypoint
# encoder starts at zero); then the procedural scenes with camera effects, validated on photos:
#   adapt pretrain --scenes runs/scenes --matcher superglue \
#       --recipe pretrain_base_superglue_lightglue_head --val-photos ../shared/photos \
#       --out runs/pretrain/sg-ds-scenes
extends: pretrain_scenes_effects

matcher:
  head: dual_softmax
