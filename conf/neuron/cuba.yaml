# CUBA LIF neuron (SLAYER semantics), the paper's values.
threshold: 1.25
current_decay: 1.0
voltage_decay: 0.3
# Surrogate gradient in lava-dl's convention: tau = tau_grad * threshold, scale = scale_grad.
# lava's default (1, 1) is nearly flat and early layers do not train; these train (see README).
tau_grad: 0.03
scale_grad: 3.0
dropout: 0.1
norm: mean_only              # mean_only | none
