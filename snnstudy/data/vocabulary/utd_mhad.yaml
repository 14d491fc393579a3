# shared gesture name: UTD-MHAD action name (right-hand actions, so wave = right hand wave)
right_hand_wave: wave
hand_clapping: clap
right_arm_clockwise: draw_circle_cw
right_arm_counter_clockwise: draw_circle_ccw
left_hand_wave: null
swipe_left: swipe_left
swipe_right: swipe_right
push: push
arm_cross: arm_cross
throw: throw
