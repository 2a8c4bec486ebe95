# Bandai-Namco-Research-Motiondataset (1 and 2) -> t2m (HumanML3D's 22 SMPL joints).
#
# The source skeleton: joint_Root (a fixed origin) > Hips > Spine > Chest > Neck > Head,
# Chest > Shoulder/UpperArm/LowerArm/Hand _L and _R, Hips > UpperLeg/LowerLeg/Foot/Toes _L and _R;
# centimetres, Y up, right-handed, _L on the body's left (+X when facing +Z, as in t2m).
#
# Proportions: SMPL's pelvis sits about 9 cm above the hip joints, Bandai-Namco's Hips only
# 2 cm, so the pelvis is placed halfway up the Hips -> Spine bone; that makes the pelvis -> hip
# bones point out and down at about 57 degrees (SMPL: about 52) instead of sideways. Along the
# back, t2m's spine1, spine2 and spine3 sit at 24%, 50% and 60% of the pelvis -> neck distance;
# Spine, Chest and a point a fifth of the way from Chest to Neck sit at 24%, 51% and 60% of it
# here. The collars are the Shoulder joints (clavicles), the t2m shoulders the UpperArm joints.
# Bone lengths need not match: joints_to_features sets the t2m target lengths along these
# directions.
name: bandai_namco
skeleton: t2m
scale: cm
axes: y_up
mirror: false
joints:
  pelvis: {Hips: 0.5, Spine: 0.5}
  left_hip: UpperLeg_L
  right_hip: UpperLeg_R
  spine1: Spine
  left_knee: LowerLeg_L
  right_knee: LowerLeg_R
  spine2: Chest
  left_ankle: Foot_L
  right_ankle: Foot_R
  spine3: {Chest: 0.8, Neck: 0.2}
  left_foot: Toes_L
  right_foot: Toes_R
  neck: Neck
  left_collar: Shoulder_L
  right_collar: Shoulder_R
  head: Head
  left_shoulder: UpperArm_L
  right_shoulder: UpperArm_R
  left_elbow: LowerArm_L
  right_elbow: LowerArm_R
  left_wrist: Hand_L
  right_wrist: Hand_R
