"""`make bench`: run every benchmark module that exists; each writes bench/results/<name>.json."""

from __future__ import annotations

import importlib
import sys
import traceback

MODULES = ["bench.bench_engine", "bench.bench_synth", "bench.bench_calib", "bench.bench_texture",
           "bench.bench_blend", "bench.bench_subject", "bench.bench_track", "bench.bench_track_drift",
           "bench.bench_shards"]


def main() -> int:
    failed = []
    for name in MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                print(f"[bench] {name}: not present, skipped")
                continue
            raise
        print(f"[bench] {name}")
        try:
            mod.main()
        except Exception:
            traceback.print_exc()
            failed.append(name)
    if failed:
        print(f"[bench] failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
