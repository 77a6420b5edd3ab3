"""Where cargo puts this workspace's build outputs, for the python scripts: asks scripts/target_dir.sh
(cargo metadata, so CARGO_TARGET_DIR and cargo config count) rather than assuming the checkout's own
target folder.

    from target_dir import release_binary   # the scripts' own folder is on sys.path when run as a script
"""

import os
import subprocess
import sys

HELPER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "target_dir.sh")


def release_binary(name, flag):
    """Path of binary NAME in cargo's release folder; exits naming FLAG (the option that overrides
    it) when cargo cannot say where that is."""
    p = subprocess.run(["bash", HELPER, "release"], capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"cannot ask cargo for its release folder ({p.stderr.strip()}); pass {flag} PATH")
    return os.path.join(p.stdout.strip(), name)
