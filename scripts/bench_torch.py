"""PyTorch side of `cargo xtask bench train-step`: the same workloads as the candle bench, on the CPU.

Prints one JSON object per line: {"name", "dtype", "median_ms", "min_ms", "n"}. Workloads (batch 8,
128x128 images, taef2 latents 16x16x32), each in float32 and with bfloat16 autocast:
  conv3x3_fwd        conv 64->64 3x3 padding 1 on (8, 64, 128, 128), forward
  conv3x3_fwd_bwd    the same, forward + input and weight gradients
  decoder_fwd        frozen taef2 decoder forward
  decoder_fwd_bwd    frozen taef2 decoder forward + backward to the latent
  train_step         proxy training step: trainable latent conv stack (below) -> frozen decoder
                     -> L1 loss -> backward -> AdamW step
The architecture follows madebyollin/taesd taesd.py (commit 5cccb12); weights are loaded from
taef2_decoder.pth, so the layer shapes are checked by load_state_dict(strict=True).

With --encoder-side N (the PyTorch side of `cargo xtask bench infer`) it instead runs the frozen
taef2 encoder (weights from taef2_encoder.pth, strict) once on one N x N image, in --dtype
float32 or bf16 (autocast), and prints {"name": "encoder", "side", "dtype", "secs", "peak_mib"}:
the seconds of loading the weights and the one forward (the candle rows include their model
load too), and the peak resident memory of the process.
"""

import argparse
import json
import os
import resource
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv(n_in, n_out, **kwargs):
    return nn.Conv2d(n_in, n_out, 3, padding=1, **kwargs)


class Clamp(nn.Module):
    def forward(self, x):
        return torch.tanh(x / 3) * 3


class Block(nn.Module):
    def __init__(self, c, use_gn=False):
        super().__init__()
        self.conv = nn.Sequential(conv(c, c), nn.ReLU(), conv(c, c), nn.ReLU(), conv(c, c))
        self.pool = (
            nn.Sequential(
                nn.Conv2d(c, 4 * c, 1, bias=False),
                nn.GroupNorm(4, 4 * c),
                nn.ReLU(),
                nn.Conv2d(4 * c, c, 1, bias=False),
            )
            if use_gn
            else None
        )
        self.skip = nn.Identity()
        self.fuse = nn.ReLU()

    def forward(self, x):
        if self.pool is not None:
            x = x + self.pool(x)
        return self.fuse(self.conv(x) + self.skip(x))


def decoder(latent_channels=32, use_gn=True):
    layers = [Clamp(), conv(latent_channels, 64), nn.ReLU()]
    for stage in range(3):
        layers += [Block(64, use_gn and stage == 0) for _ in range(3)]
        layers += [nn.Upsample(scale_factor=2), conv(64, 64, bias=False)]
    layers += [Block(64), conv(64, 3)]
    return nn.Sequential(*layers)


def encoder(latent_channels=32, use_gn=True):
    layers = [conv(3, 64), Block(64)]
    for stage in range(3):
        layers += [conv(64, 64, stride=2, bias=False)]
        layers += [Block(64, use_gn and stage == 2) for _ in range(3)]
    layers += [conv(64, latent_channels)]
    return nn.Sequential(*layers)


def encoder_run(args):
    """One encoder forward on an N x N image: {"secs", "peak_mib"} (see the module docstring)."""
    x = torch.rand(1, 3, args.encoder_side, args.encoder_side, generator=torch.Generator().manual_seed(0))
    t = time.perf_counter()
    enc = encoder()
    sd = torch.load(os.path.join(args.vae_dir, "taef2_encoder.pth"), map_location="cpu", weights_only=True)
    enc.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
    enc.requires_grad_(False)
    with torch.no_grad():
        if args.dtype == "bf16":
            with torch.autocast("cpu", dtype=torch.bfloat16):
                z = enc(x)
        else:
            z = enc(x)
    secs = time.perf_counter() - t
    assert z.shape[1:] == (32, args.encoder_side // 8, args.encoder_side // 8), z.shape
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"name": "encoder", "side": args.encoder_side, "dtype": args.dtype,
                      "secs": secs, "peak_mib": peak_mib}), flush=True)


class LatentStack(nn.Module):
    """The proxy trainable network of train_step (same as the candle bench's)."""

    def __init__(self, c_lat=32, width=128):
        super().__init__()
        self.c1 = conv(c_lat, width)
        self.n1 = nn.GroupNorm(8, width)
        self.c2 = conv(width, width)
        self.n2 = nn.GroupNorm(8, width)
        self.c3 = conv(width, width)
        self.c4 = conv(width, c_lat)

    def forward(self, z):
        h = F.silu(self.n1(self.c1(z)))
        h = F.silu(self.n2(self.c2(h)))
        h = F.silu(self.c3(h))
        return z + self.c4(h)


def timeit(fn, reps, warmup=1):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts), min(ts)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--vae-dir", default=os.environ.get("SPACER_VAE_DIR", "../shared/models/taef2"))
    p.add_argument("--threads", type=int, default=int(os.environ.get("RAYON_NUM_THREADS", "2")))
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--only", default="", help="comma-separated workload names")
    p.add_argument("--encoder-side", type=int, default=0,
                   help="time the taef2 encoder on one image of this side instead")
    p.add_argument("--dtype", choices=["float32", "bf16"], default="float32",
                   help="the encoder's precision (with --encoder-side)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.encoder_side:
        encoder_run(args)
        return

    dec = decoder()
    sd = torch.load(os.path.join(args.vae_dir, "taef2_decoder.pth"), map_location="cpu", weights_only=True)
    dec.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
    dec.requires_grad_(False)

    b, s = args.batch, args.size
    lat = s // 8
    x64 = torch.randn(b, 64, s, s)
    conv64 = conv(64, 64)
    z = torch.randn(b, 32, lat, lat)
    target = torch.rand(b, 3, s, s)
    stack = LatentStack()
    opt = torch.optim.AdamW(stack.parameters(), lr=1e-4)

    def conv_fwd():
        with torch.no_grad():
            conv64(x64)

    def conv_fwd_bwd():
        xv = x64.clone().requires_grad_(True)
        conv64.zero_grad(set_to_none=True)
        conv64(xv).sum().backward()

    def dec_fwd():
        with torch.no_grad():
            dec(z)

    def dec_fwd_bwd():
        zv = z.clone().requires_grad_(True)
        dec(zv).sum().backward()

    def train_step():
        opt.zero_grad(set_to_none=True)
        img = dec(stack(z))
        loss = (img.float() - target).abs().mean()
        loss.backward()
        opt.step()

    workloads = [
        ("conv3x3_fwd", conv_fwd),
        ("conv3x3_fwd_bwd", conv_fwd_bwd),
        ("decoder_fwd", dec_fwd),
        ("decoder_fwd_bwd", dec_fwd_bwd),
        ("train_step", train_step),
    ]
    only = {w for w in args.only.split(",") if w}
    for dtype in ["float32", "bf16"]:
        for name, fn in workloads:
            if only and name not in only:
                continue
            if dtype == "bf16":
                def run(fn=fn):
                    with torch.autocast("cpu", dtype=torch.bfloat16):
                        fn()
            else:
                run = fn
            med, mn = timeit(run, args.reps)
            print(json.dumps({"name": name, "dtype": dtype, "median_ms": med, "min_ms": mn, "n": args.reps}), flush=True)


if __name__ == "__main__":
    main()
