# CUBA LIF neuron (SLAYER semantics), the paper's values.
defaults:
  - /CubaConfig@_here_   # types, choices and ranges (snnstudy/model/neuron_models.py)
  - _self_

name: cuba                   # snnstudy.model.neuron_models.NEURONS
threshold: 1.25              # > 0
current_decay: 1.0           # in [0, 1], the fraction lost per step
voltage_decay: 0.3           # in [0, 1]
# Surrogate gradient ds/dv = scale/(2 tau) exp(-|v - threshold|/tau) in lava-dl's convention:
# tau = 100 * tau_grad * threshold, scale = 0.1 * scale_grad. lava's default (1, 1) is nearly
# flat (peak 4e-4) and early layers do not train; these (lava's tutorials') do.
tau_grad: 0.03
scale_grad: 3.0
dropout: 0.1                 # in [0, 1)
# float: float states and weights (fast; studies) | exact: lava-dl 0.6.0's fixed-point numerics
# bit for bit (8-bit weights, integer states), to reproduce SLAYER results or export to Lava.
mode: float
norm: mean_only              # mean_only | none
