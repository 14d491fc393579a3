# Shared gesture vocabulary: label order of every multi-source split.
# core: gestures present in both an event dataset (DVS-Gesture) and a depth dataset (UTD).
core:
  - right_hand_wave
  - hand_clapping
  - right_arm_clockwise
  - right_arm_counter_clockwise
# extended: core plus gestures found in one modality only (the synthetic body's repertoire).
extended:
  - right_hand_wave
  - hand_clapping
  - right_arm_clockwise
  - right_arm_counter_clockwise
  - left_hand_wave
  - swipe_left
  - swipe_right
  - push
  - arm_cross
  - throw
