"""Vendor three.js into the report package from an npm tarball (``npm pack three``).

Copies, byte for byte, the files the 4D player needs into
``capture_pipeline/report/vendor/three/``: ``LICENSE``, ``build/three.core.js``,
``build/three.module.js`` (the ES module build: ``WebGLRenderer`` lives there, the rest in
``three.core.js``) and ``examples/jsm/controls/OrbitControls.js``, and writes
``VERSION.json`` (the package version, the tarball's npm ``integrity`` string and each
file's SHA-256).  The report turns the modules into one classic script when it writes a
site (:func:`capture_pipeline.report.player.classic_three`): Chromium loads no ES module
from ``file://``.

Usage: ``npm pack three && python scripts/vendor_three.py three-<version>.tgz``.
"""

from __future__ import annotations

import base64
import hashlib
import json
import sys
import tarfile
from pathlib import Path

DEST = Path(__file__).resolve().parents[1] / "capture_pipeline" / "report" / "vendor" / "three"
FILES = {"LICENSE": "package/LICENSE",
         "three.core.js": "package/build/three.core.js",
         "three.module.js": "package/build/three.module.js",
         "OrbitControls.js": "package/examples/jsm/controls/OrbitControls.js"}


def main(tgz: str) -> int:
    raw = Path(tgz).read_bytes()
    integrity = "sha512-" + base64.b64encode(hashlib.sha512(raw).digest()).decode()
    DEST.mkdir(parents=True, exist_ok=True)
    with tarfile.open(tgz, "r:gz") as tar:
        version = json.loads(tar.extractfile("package/package.json").read())["version"]
        digests = {}
        for name, member in FILES.items():
            data = tar.extractfile(member).read()
            (DEST / name).write_bytes(data)
            digests[name] = hashlib.sha256(data).hexdigest()
    doc = {"package": "three", "version": version, "source": f"npm pack three@{version}",
           "integrity": integrity, "files": {n: {"from": FILES[n], "sha256": d} for n, d in digests.items()}}
    (DEST / "VERSION.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(f"three {version} -> {DEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
