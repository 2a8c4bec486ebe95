# dcmotion's own BVH files (`write_bvh`, `dcmotion export`, `dcmotion generate`): the 22 t2m
# joints under their own names, metres, Y up. Use it to bring edited BVH files back:
#   dcmotion prepare bvh SRC --captions captions.csv --map t2m --out DIR
name: t2m
skeleton: t2m
scale: m
axes: y_up
mirror: false
joints:
  pelvis: pelvis
  left_hip: left_hip
  right_hip: right_hip
  spine1: spine1
  left_knee: left_knee
  right_knee: right_knee
  spine2: spine2
  left_ankle: left_ankle
  right_ankle: right_ankle
  spine3: spine3
  left_foot: left_foot
  right_foot: right_foot
  neck: neck
  left_collar: left_collar
  right_collar: right_collar
  head: head
  left_shoulder: left_shoulder
  right_shoulder: right_shoulder
  left_elbow: left_elbow
  right_elbow: right_elbow
  left_wrist: left_wrist
  right_wrist: right_wrist
