"""``fitngp config``: validate a config file or show every key with its default."""

from __future__ import annotations

from fitngp.config import SECTION_TYPES, load_config
from fitngp.options import describe


def cmd_config(args) -> int:
    cfg = load_config(args.config, files=True)
    if args.show:
        for name, cls in SECTION_TYPES.items():
            print(f"{name}:  # {(cls.__doc__ or cls.__name__).strip().splitlines()[0]}")
            print(describe(cls, 2))
    else:
        print(f"{cfg.source}: ok")
    return 0
