"""Private mount namespaces for tests that need a read-only or full file system."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import tempfile


@functools.cache
def unshare_prefix() -> tuple[str, ...] | None:
    """A command prefix that runs its argument in a private mount namespace where it may
    mount (root: ``unshare --mount``; else a user namespace), or None where none works."""
    exe = shutil.which("unshare")
    if exe is None:
        return None
    variants: list[tuple[str, ...]] = [
        (exe, "--user", "--map-root-user", "--mount", "--propagation", "private")
    ]
    if os.geteuid() == 0:
        variants.insert(0, (exe, "--mount", "--propagation", "private"))
    with tempfile.TemporaryDirectory() as probe:
        for prefix in variants:
            script = 'mount -t tmpfs -o size=64k tmpfs "$0" && touch "$0/x"'
            try:
                done = subprocess.run(
                    [*prefix, "sh", "-c", script, probe], capture_output=True, timeout=30
                )
            except (OSError, subprocess.SubprocessError):
                continue
            if done.returncode == 0 and not os.listdir(probe):
                return prefix
    return None
