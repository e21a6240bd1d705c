"""The example method of docs/extending.md, run as written there: this module executes the page's
marked code block as its own source and registers the method (``entropy_bc`` and ``entropy_bc_irm``),
so that every test over the registered methods runs it. Worker processes that unpickle its config
import this module and so register it too."""

from __future__ import annotations

import re
from pathlib import Path

from icil.methods.registry import BASE_METHODS, register

EXTENDING = Path(__file__).resolve().parents[1] / "docs" / "extending.md"
MARKER = "<!-- example-method -->"
NAME = "entropy_bc"
METHODS = [NAME, f"{NAME}_irm"]


def example_source(page: Path = EXTENDING) -> str:
    """The Python block right after the marker on ``page``."""
    text = page.read_text()
    found = re.search(re.escape(MARKER) + r"\s*```python\n(.*?)```", text, flags=re.S)
    if found is None:
        raise AssertionError(f"{page}: no ```python block after {MARKER}")
    return found.group(1)


exec(compile(example_source(), str(EXTENDING), "exec"), globals())
if NAME not in BASE_METHODS:
    register(NAME, EntropyBC, EntropyBCConfig)  # noqa: F821  (defined by the page's code)
