"""Read a TOML file of ours (pipeline, campaign, stage config, model geometry) as a dict.

`read_toml(path, what)` raises TsidError naming the file when it is missing, not UTF-8 or not
valid TOML; `what` names the kind of file in the message ("pipeline file", "campaign file", ...).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from .errors import TsidError


def read_toml(path: Path | str, what: str = "file") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise TsidError(f"{path}: {what} not found")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise TsidError(f"{path}: not valid TOML ({err})") from None
    except OSError as err:
        raise TsidError(f"{path}: cannot read the {what} ({err.strerror})") from None
