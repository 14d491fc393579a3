# The paper's logarithmic variant: t_s = (1 - log1p(d)/log1p(d_max)) / fps.
defaults:
  - ttfs_linear
  - _self_

transform: log
