# Event + depth ROS bags (ROS1 .bag, ROS2 folders / .db3 / .mcap), e.g. ATIS + RealSense.
name: rosbag
root: ${oc.env:SNNSTUDY_ROSBAG_ROOT,null}   # a bag, or a folder searched recursively for bags
event_topic: null           # null = auto (Prophesee/dvs EventArray, EventPacket EVT3)
depth_topic: null           # null = auto (a sensor_msgs/Image topic with "depth" in its name)
modalities: [event, depth]  # topics that must be present
labels: csv                 # csv: <bag>_labels.csv (DVS-Gesture columns, us from bag start)
                            # per_bag: one label per bag from bag_labels or the parent folder
bag_labels: {}              # bag stem -> class name (labels=per_bag)
classes: [right_hand_wave, left_hand_wave, hand_clapping, right_arm_clockwise,
          right_arm_counter_clockwise, swipe_left, swipe_right, push, arm_cross, throw]
subject_pattern: '(?:user|subject|s)(\d+)'   # subject number from the bag name
test_subjects: []
val_subjects: []            # subjects of your bags held out for validation (none by default: no fixed protocol)
fps: null                   # null = from the depth stamps
clip_ms: null               # keep only the first clip_ms of each sample (null = all)
window_ms: null             # deprecated name of clip_ms (accepted with a warning for one release)
crop: null
resize: null                # [w, h] for both, or {event: [w, h], depth: [w, h]}: scale down to it before caching
vocabulary: null
on_error: skip
cache: true
