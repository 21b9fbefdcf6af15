"""Runs TetGen on one surface in its own process: TetGen aborts its process on some bad surfaces.

Usage: python _tetgen_worker.py IN.npz OUT.npz. IN holds vertices, faces and the switches as keyword
arguments of ``tetgen.TetGen.tetrahedralize``; OUT gets nodes and tets. TetGen's own refusal is
written to stderr with exit status 3. Imports nothing of mcd, so it starts in a fraction of a second.
"""
import json
import sys

import numpy as np
import tetgen


def main(src: str, dst: str) -> int:
    data = np.load(src)
    options = json.loads(str(data["options"]))
    try:
        nodes, tets, *_ = tetgen.TetGen(data["vertices"], data["faces"]).tetrahedralize(**options)
    except RuntimeError as err:
        print(err, file=sys.stderr)
        return 3
    with open(dst, "wb") as fh:
        np.savez(fh, nodes=np.asarray(nodes, dtype=np.float64), tets=np.asarray(tets, dtype=np.int64))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1], sys.argv[2]))
