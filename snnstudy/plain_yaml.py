"""YAML from outside (a store's config artifacts) read as plain data: YAML's plain types only,
no aliases, bounded nesting; each refusal goes to the caller's ``refuse(key, why)``, which names
the file."""

from __future__ import annotations

#: Nesting deeper than any config of the project (the YAML parser recurses per level).
MAX_DEPTH = 32


def plain_yaml(text: str, refuse):
    """``text`` as YAML's plain types, with no aliases (a few bytes of them expand without bound)."""
    import yaml

    def bad_yaml(exc):
        mark = getattr(exc, "problem_mark", None)
        refuse(f"line {mark.line + 1}" if mark else "", f"not YAML ({getattr(exc, 'problem', None) or exc})")

    try:
        events = list(yaml.parse(text, Loader=yaml.SafeLoader))  # a flat stream: no recursion yet
    except yaml.YAMLError as exc:
        bad_yaml(exc)
    depth = 0
    for event in events:
        if isinstance(event, yaml.AliasEvent):
            refuse(f"line {event.start_mark.line + 1}", f"a YAML alias (*{event.anchor}): a config has none")
        depth += isinstance(event, yaml.CollectionStartEvent) - isinstance(event, yaml.CollectionEndEvent)
        if depth > MAX_DEPTH:
            refuse(f"line {event.start_mark.line + 1}", f"nested deeper than {MAX_DEPTH} levels")
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        bad_yaml(exc)
    except ValueError as exc:  # an integer of more digits than Python converts
        refuse("", f"not a config ({exc})")
