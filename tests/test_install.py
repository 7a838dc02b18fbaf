"""`make install` hands uv the package sources pip is configured with (tools/pip_sources.py)."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO

sys.path.insert(0, str(REPO / "tools"))
from pip_sources import uv_options


def test_pip_sources_become_uv_options_each_once_in_order():
    listing = "\n".join(
        [
            ":env:.find-links='/opt/wheels'",
            "global.cert='/etc/ssl/certs/ca-certificates.crt'",
            "global.extra-index-url='file:///opt/a/simple file:///opt/b/simple'",
            "global.find-links='/opt/wheels'",
            "global.index-url='https://mirror.example/simple'",
            "user.index-url='https://other.example/simple'",
        ]
    )
    assert uv_options(listing) == [
        "--index-url",
        "https://other.example/simple",  # pip takes one index-url: the last scope read wins
        "--find-links",
        "/opt/wheels",
        "--extra-index-url",
        "file:///opt/a/simple",
        "--extra-index-url",
        "file:///opt/b/simple",
    ]
    assert uv_options("global.cert='/x'\nglobal.timeout='60'") == []  # no sources: uv uses PyPI


def test_the_helper_runs_on_this_machines_pip():
    printed = subprocess.run(
        [sys.executable, str(REPO / "tools" / "pip_sources.py")], capture_output=True, text=True, check=True
    )
    assert printed.stdout.endswith("\n") and "\n" not in printed.stdout[:-1] and "'" not in printed.stdout
