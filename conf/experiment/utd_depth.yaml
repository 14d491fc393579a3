# @package _global_
# The depth arm on UTD-MHAD (Chen, Jafari, Kehtarnavaz, ICIP 2015), cross-subject: train on subjects
# 1, 3, 5, 7 and test on 2, 4, 6, 8 (python -m snnstudy +experiment=utd_depth data.root=DIR).
# Every choice below was made on validation only (train on 1, 3, 5; validate on 7); the figures
# are in sweeps/utd_depth/REPORT.md. DRAFT: values are being measured.
defaults:
  - override /data: utd_mhad
  - override /arm: depth
  - override /encoding: ttfs_linear

data:
  val_subjects: []
  val_without_test: [7]
  person_crop: true
  resize: [32, 48]

encoding:
  depth:
    timing: fit
    size: [32, 48]

topology:
  input_pool: 1

tracking:
  experiment: utd_depth
