# shared gesture name: DVS-Gesture class name (null = not in this dataset)
right_hand_wave: right_hand_wave
hand_clapping: hand_clapping
right_arm_clockwise: right_arm_clockwise
right_arm_counter_clockwise: right_arm_counter_clockwise
left_hand_wave: left_hand_wave
swipe_left: null
swipe_right: null
push: null
arm_cross: null
throw: null
