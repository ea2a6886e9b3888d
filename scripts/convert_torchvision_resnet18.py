"""Convert a torchvision ResNet18 checkpoint (``resnet18-*.pth``, a state dict saved with
``torch.save``) into a weights file for ``prefekf run --encoder resnet18 --encoder-weights
FILE`` (docs/pixels.md, "Weights files").

    pip install torch --index-url https://download.pytorch.org/whl/cpu   # CPU build; PyPI's wheel pulls CUDA
    python scripts/convert_torchvision_resnet18.py resnet18-f37072fd.pth resnet18.safetensors

The checkpoint must already be on this machine: nothing is downloaded. The parameter names
are torchvision's and stay as they are; ``fc.*`` (ImageNet's classifier) and
``num_batches_tracked`` are dropped, and the first convolution stays for single frames (3
input channels): prefekf inflates it over the frame stack when it loads the file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from prefekf.learning.encoder_weights import write_safetensors
from prefekf.maths.resnet18 import ResNet18


def convert(src: Path, dst: Path) -> Path:
    try:
        import torch
    except ImportError:
        raise SystemExit("this converter needs torch: pip install torch --index-url https://download.pytorch.org/whl/cpu") from None
    state = torch.load(src, map_location="cpu", weights_only=True)
    arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in state.items()
              if not k.startswith("fc.") and not k.endswith("num_batches_tracked")}
    import jax

    want = ResNet18(frame_stack=1).init(jax.random.key(0))
    missing, unknown = sorted(set(want) - set(arrays)), sorted(set(arrays) - set(want))
    if missing or unknown:
        raise SystemExit(f"{src}: not a torchvision ResNet18 state dict (missing {missing[:3]}, unknown {unknown[:3]})")
    if dst.suffix == ".npz":
        np.savez(dst, **arrays)
        return dst
    return write_safetensors(dst, arrays)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", type=Path, help="torchvision ResNet18 .pth file (a state dict)")
    ap.add_argument("out", type=Path, help="weights file to write: .safetensors or .npz")
    a = ap.parse_args()
    print(f"wrote {convert(a.checkpoint, a.out)}")


if __name__ == "__main__":
    main()
