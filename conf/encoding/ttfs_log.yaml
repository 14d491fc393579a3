# The paper's logarithmic TTFS variant for depth: t_s = (1 - log1p(d)/log1p(d_max)) / fps.
defaults:
  - ttfs_linear
  - override depth: ttfs_log
  - _self_
