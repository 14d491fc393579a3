# shared gesture name: UTD Kinect-V2 action name (only a1 and a10 are verified names)
right_hand_wave: right_hand_high_wave
hand_clapping: hand_clap
