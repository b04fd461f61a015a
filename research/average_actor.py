#!/usr/bin/env python3
"""Average the actor weights of several SAC checkpoints into a new checkpoint, for evaluation.

    python3 research/average_actor.py OUT_DIR CKPT_DIR [CKPT_DIR ...]

OUT_DIR becomes a copy of the last CKPT_DIR whose `actor.safetensors` holds the element-wise
mean of every given checkpoint's actor (same header, same layout), with the manifest's size and
CRC-32 of that file rewritten, so that `alsac eval --checkpoint OUT_DIR` loads it like any
other. The critics, targets and optimiser are the last checkpoint's, untouched: the result is
for evaluation only, not for resuming.

Why (research/LOG.md, "The late checkpoints averaged"): with the cost constraint the final
policy's place along the success-safety trade-off moved by about +-5 points between kept
checkpoints, while the mean of the checkpoints sat where the constraint put it. Averaging the
late actors in weight space is the cheapest test of whether a Polyak-averaged actor would give
that mean as one policy. Standard library only (no numpy on the machine).
"""
import array
import json
import shutil
import struct
import sys
import zlib
from pathlib import Path


def read_safetensors(path):
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    return raw[: 8 + n], header, raw[8 + n :]


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__)
    out = Path(argv[1])
    ckpts = [Path(a) for a in argv[2:]]
    if out.exists():
        sys.exit(f"{out}: exists; refusing to overwrite")
    prefix, header, last_data = read_safetensors(ckpts[-1] / "actor.safetensors")
    sums = {}
    for c in ckpts:
        p, h, data = read_safetensors(c / "actor.safetensors")
        if p != prefix:
            sys.exit(f"{c}/actor.safetensors: a different header from {ckpts[-1]}")
        for name, t in h.items():
            if name == "__metadata__":
                continue
            if t["dtype"] != "F32":
                sys.exit(f"{c}/actor.safetensors: {name} is {t['dtype']}, only F32 is averaged")
            b, e = t["data_offsets"]
            v = array.array("f")
            v.frombytes(data[b:e])
            acc = sums.setdefault(name, [0.0] * len(v))
            for i, x in enumerate(v):
                acc[i] += x
    body = bytearray(len(last_data))
    for name, acc in sums.items():
        b, e = header[name]["data_offsets"]
        mean = array.array("f", (x / len(ckpts) for x in acc))
        body[b:e] = mean.tobytes()
    shutil.copytree(ckpts[-1], out)
    blob = prefix + bytes(body)
    (out / "actor.safetensors").write_bytes(blob)
    manifest = json.loads((out / "manifest.json").read_text())
    for f in manifest["files"]:
        if f["name"] == "actor.safetensors":
            f["bytes"] = len(blob)
            f["crc32"] = zlib.crc32(blob)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    print(f"{out}: the mean of {len(ckpts)} actors, {sum(len(a) for a in sums.values())} floats")


if __name__ == "__main__":
    main(sys.argv)
