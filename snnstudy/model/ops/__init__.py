"""The ``torch.autograd.Function``s of the neurons and blocks, most of them binding the C kernels
(``snnstudy.model.native``) with a pure-torch fallback of the same values.

``common``: time-major memory and the kernels' calling convention; ``neuron``: float-mode
recurrences and the fused neuron; ``exact``: lava's fixed-point recurrences; ``conv`` and
``dense``: zero-skipping synapses (``conv`` also fused with the neuron); ``pool``: the sum pool;
``delay``: the axonal delay. Nothing is imported here, so importing one op loads only its own
dependencies (see ``snnstudy.model.neuron`` for why that matters).
"""
