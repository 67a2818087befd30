"""Write a copy of a checkpoint whose descriptor has the azimuth spectrum appended (model/spectrum.py).

    python scripts/add_azimuth_spectrum.py model/weights/cctnet.pt --bins 8 --weight 3 \
        --out runs/cctnet_spectrum.pt

The weights are copied unchanged (in the source's storage dtype): the spectrum term has none, so only the
config's ``azimuth_spectrum_bins`` and ``azimuth_spectrum_weight`` change, and the descriptor with them.
The copy gets its own version (the source's plus ``+spectrum<bins>w<weight>``), so maps and snapshots made
with one are never taken for the other's (they are matched by the file's checksum too).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> None:
    from model.cctnet import build_model
    from model.checkpoint import load_model, save_checkpoint

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", type=Path, help="a cctnet checkpoint")
    ap.add_argument("--bins", type=int, required=True, help="DFT bins 1..BINS of the column features")
    ap.add_argument("--weight", type=float, required=True, help="the spectrum's weight in the cosine")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    source = load_model(args.source)
    try:
        config = replace(source.config, azimuth_spectrum_bins=args.bins, azimuth_spectrum_weight=args.weight)
    except ValueError as exc:
        raise SystemExit(f"invalid spectrum settings: {exc}") from None
    net = build_model(config)
    net.load_state_dict(source.net.state_dict(), strict=True)
    stored = torch.load(args.source, map_location="cpu", weights_only=True)
    meta = dict(source.meta)
    meta["version"] = f"{source.version}+spectrum{args.bins}w{args.weight:g}"
    meta["azimuth_spectrum"] = {"source_sha256": source.checksum, "bins": args.bins, "weight": args.weight}
    checksum = save_checkpoint(args.out, net, source.spec, meta, half=stored["weights_dtype"] == "float16")
    print(json.dumps({"target": str(args.out), "sha256": checksum, "version": meta["version"],
                      "descriptor_dim": config.output_dim}, indent=2))


if __name__ == "__main__":
    main()
