"""`gassidy-viewer`: the live viser viewer (SPEC §8). Not built yet."""
from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print(
        "gassidy-viewer is not built yet: the live viewer arrives with the SLAM core. "
        "Use `gassidy render-demo` for now.",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
