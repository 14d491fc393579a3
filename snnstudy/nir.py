"""NIR interchange: ``snnstudy.nir.export(net, path)`` writes an event or depth SCNN as a NIR graph,
``snnstudy.nir.load(path)`` rebuilds it. The parameter mapping is documented in
``snnstudy.model.nir``."""

from .model.nir import DEFAULT_DT, export, from_graph, load, to_graph, unsupported, without_delays

__all__ = ["DEFAULT_DT", "export", "load", "to_graph", "from_graph", "without_delays", "unsupported"]
