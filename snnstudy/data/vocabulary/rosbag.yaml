# shared gesture name: class name used in the bags' labels (the recordings use the shared names)
right_hand_wave: right_hand_wave
hand_clapping: hand_clapping
right_arm_clockwise: right_arm_clockwise
right_arm_counter_clockwise: right_arm_counter_clockwise
left_hand_wave: left_hand_wave
swipe_left: swipe_left
swipe_right: swipe_right
push: push
arm_cross: arm_cross
throw: throw
