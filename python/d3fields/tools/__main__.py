"""python -m d3fields.tools convert-dinov2 IN.pth OUT.safetensors [--heads N]

Converts the DINOv2 authors' checkpoint to the safetensors file the engine reads (needs
PyTorch to read the pickle). Exit status 2 with a message when the file cannot be converted.
"""

import argparse
import sys

from .convert import ConvertError, convert_dinov2


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m d3fields.tools")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("convert-dinov2", help="the authors' .pth to safetensors")
    c.add_argument("src", help="dinov2_vit*14[_reg4]_pretrain.pth")
    c.add_argument("dst", help="OUT.safetensors")
    c.add_argument("--heads", type=int, help="attention heads (default: the released model's for the width)")
    a = p.parse_args(argv)
    try:
        meta = convert_dinov2(a.src, a.dst, a.heads)
    except ConvertError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{a.dst}: {meta['num_heads']} heads, {meta['num_register_tokens']} registers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
