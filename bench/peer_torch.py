#!/usr/bin/env python3
"""PyTorch peer for `wamctl bench`: the paper-width Wan block, the DoT action head written from
docs/design.md §5.1-§5.3 and the released Faster-WAM head written from §13, in f32, in bf16 and in
int8, on 2 CPU threads, timed alternately with this project's own stages (`wamctl bench peer`,
which prints the same stages as JSON).

PyTorch's int8 is its dynamic quantization (`torch.ao.quantization.quantize_dynamic` of every
`Linear` to qint8 with its default config: one scale per weight tensor, each input quantized
per tensor as it comes (to 7 bits: `reduce_range`), the products in int8 on fbgemm; everything
else in f32), which is coarser than our Q8_0 blocks of 32 on both sides; the figures compare
speed, not numbers.

Not part of CI or the tests (PyTorch is a ~5 GB install). Run from the repository root:

    python3 -m venv /tmp/torch && /tmp/torch/bin/pip install torch numpy
    cargo build --release
    /tmp/torch/bin/python bench/peer_torch.py --wamctl target/release/wamctl --rounds 3

It prints every stage's median over the rounds for both sides and each of ours as a ratio to
PyTorch in its faster dtype on this CPU (BENCHMARKS.md keeps the figures). Stages: the paper-width
block, the full KV-Fusion action head, and the released Faster-WAM head (Lite KV-Fusion + 10 steps).
"""
import argparse
import json
import math
import statistics
import subprocess
import time

import torch
import torch.nn.functional as F

torch.set_num_threads(2)
torch.manual_seed(0)

# The paper shape (docs/design.md §7, §9): hub dim 3072, ffn 14336, 24 x 128 heads, 98 tokens (grid 1 x 7
# x 14), 129 context rows (128 prompt rows + proprio); the action head dim 1024, ffn 4096, width
# 24 x 128, horizon 32, 30 hub layers, 10 steps.
DIM, FFN, HEADS, HD, S, CTX = 3072, 14336, 24, 128, 98, 129
GRID = (1, 7, 14)
A_DIM, A_FFN, HORIZON, ACTION, LAYERS, STEPS = 1024, 4096, 32, 7, 30, 10
EPS = 1e-6


def rope_tables(positions_per_pair, hd):
    """cos, sin [rows, hd/2] from angles [rows, hd/2]."""
    return torch.cos(positions_per_pair), torch.sin(positions_per_pair)


def rope3d_angles(grid, hd, theta=10000.0):
    d_hw = hd // 3
    d_t = hd - 2 * d_hw
    f, h, w = grid
    t_idx, h_idx, w_idx = torch.meshgrid(
        torch.arange(f), torch.arange(h), torch.arange(w), indexing="ij"
    )
    parts = []
    for idx, d in ((t_idx, d_t), (h_idx, d_hw), (w_idx, d_hw)):
        freqs = theta ** (-2.0 * torch.arange(d // 2, dtype=torch.float64) / d)
        parts.append(idx.reshape(-1, 1).double() * freqs)
    return torch.cat(parts, dim=1).float()  # [S, hd/2]


def rope1d_angles(n, hd, theta=10000.0):
    freqs = theta ** (-2.0 * torch.arange(hd // 2, dtype=torch.float64) / hd)
    return (torch.arange(n).double().reshape(-1, 1) * freqs).float()


def apply_rope(x, cos, sin, heads, conj=False):
    """Interleaved RoPE on x [rows, heads*hd]: pairs (2r, 2r+1) times e^{i angle}."""
    rows = x.shape[0]
    x = x.view(rows, heads, -1, 2)
    a, b = x[..., 0], x[..., 1]
    c, s = cos.unsqueeze(1).to(x.dtype), sin.unsqueeze(1).to(x.dtype)
    if conj:
        s = -s
    out = torch.stack((a * c - b * s, a * s + b * c), dim=-1)
    return out.view(rows, -1)


def rms(x, w):
    return x * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + EPS).to(x.dtype) * w


def attention(q, k, v, heads):
    """q [sq, heads*hd], k, v [sk, heads*hd]."""
    sq, sk = q.shape[0], k.shape[0]
    q = q.view(sq, heads, -1).transpose(0, 1)
    k = k.view(sk, heads, -1).transpose(0, 1)
    v = v.view(sk, heads, -1).transpose(0, 1)
    o = F.scaled_dot_product_attention(q, k, v)
    return o.transpose(0, 1).reshape(sq, -1)


class Block(torch.nn.Module):
    """docs/design.md §5.1 step 4 (one Wan block, prompt K/V cached), or §5.3's action block (no cross)."""

    def __init__(self, dim, width, ffn, cross):
        super().__init__()
        lin = lambda i, o: torch.nn.Linear(i, o)  # noqa: E731
        self.q, self.k, self.v, self.o = lin(dim, width), lin(dim, width), lin(dim, width), lin(width, dim)
        self.norm_q = torch.nn.Parameter(torch.ones(width))
        self.norm_k = torch.nn.Parameter(torch.ones(width))
        self.cross = cross
        if cross:
            self.cq, self.co = lin(dim, width), lin(width, dim)
            self.cnorm_q = torch.nn.Parameter(torch.ones(width))
            self.norm3 = torch.nn.LayerNorm(dim, eps=EPS)
        self.ffn0, self.ffn2 = lin(dim, ffn), lin(ffn, dim)
        self.modulation = torch.nn.Parameter(torch.randn(6, dim) / dim**0.5)

    def forward(self, x, t_mod, cos, sin, heads, extra_kv=None, ctx_kv=None):
        sh1, sc1, g1, sh2, sc2, g2 = (self.modulation + t_mod).unbind(0)
        h = F.layer_norm(x, x.shape[-1:], eps=EPS) * (1 + sc1) + sh1
        q = apply_rope(rms(self.q(h), self.norm_q), cos, sin, heads)
        k = apply_rope(rms(self.k(h), self.norm_k), cos, sin, heads)
        v = self.v(h)
        if extra_kv is not None:
            k = torch.cat((k, extra_kv[0]))
            v = torch.cat((v, extra_kv[1]))
        x = x + g1 * self.o(attention(q, k, v, heads))
        if self.cross:
            h = self.norm3(x)
            cq = rms(self.cq(h), self.cnorm_q)
            x = x + self.co(attention(cq, ctx_kv[0], ctx_kv[1], heads))
        h = F.layer_norm(x, x.shape[-1:], eps=EPS) * (1 + sc2) + sh2
        return x + g2 * self.ffn2(F.gelu(self.ffn0(h), approximate="tanh"))


class ActionSampler(torch.nn.Module):
    """docs/design.md §5.3's action expert (one block, as the paper preset's L_a = 1) and its shift-5 Euler
    sampler over fused video keys and values."""

    def __init__(self):
        super().__init__()
        width = HEADS * HD
        self.action_encoder = torch.nn.Linear(ACTION, A_DIM)
        self.block = Block(A_DIM, width, A_FFN, cross=False)
        self.head = torch.nn.Linear(A_DIM, ACTION)
        s = 5.0
        u = [1 - k / STEPS for k in range(STEPS + 1)]
        self.sigmas = [s * x / (1 + (s - 1) * x) for x in u]
        # The N steps' t_mod, precomputed once as ours are.
        self.register_buffer("t_mods", torch.randn(STEPS, 6, A_DIM) * 0.1)

    def sample(self, fk, fv, noise, cos_a, sin_a):
        x = noise
        for k in range(STEPS):
            a = self.action_encoder(x)
            a = self.block(a, self.t_mods[k], cos_a, sin_a, HEADS, extra_kv=(fk, fv))
            x = x + self.head(a) * (self.sigmas[k + 1] - self.sigmas[k])
        return x


class ActionHead(ActionSampler):
    """docs/design.md §5.2 (fast path: mix layers, undo 3D RoPE once, project per head) and §5.3."""

    def __init__(self):
        super().__init__()
        width = HEADS * HD
        self.w_k = torch.nn.Parameter(torch.randn(width, width) / width**0.5)
        self.w_v = torch.nn.Parameter(torch.randn(width, width) / width**0.5)
        self.layer_mix = torch.nn.Parameter(torch.full((HEADS, LAYERS), 1.0 / LAYERS))
        self.dock_norm = torch.nn.Parameter(torch.ones(width))

    def dock(self, k_cache, v_cache, cos3, sin3, cos1, sin1):
        width = HEADS * HD
        mk = torch.einsum("hl,lsd->hsd", self.layer_mix, k_cache)
        mv = torch.einsum("hl,lsd->hsd", self.layer_mix, v_cache)
        mk = apply_rope(mk.reshape(HEADS * S, width), cos3.repeat(HEADS, 1), sin3.repeat(HEADS, 1), HEADS, conj=True)
        wk = self.w_k.view(HEADS, HD, width)
        wv = self.w_v.view(HEADS, HD, width)
        fk = torch.einsum("hsd,hed->she", mk.view(HEADS, S, width), wk).reshape(S, width)
        fv = torch.einsum("hsd,hed->she", mv, wv).reshape(S, width)
        fk = apply_rope(rms(fk, self.dock_norm), cos1, sin1, HEADS)
        return fk, fv

    def forward(self, k_cache, v_cache, noise, cos3, sin3, cos1_video, sin1_video, cos_a, sin_a):
        fk, fv = self.dock(k_cache, v_cache, cos3, sin3, cos1_video, sin1_video)
        return self.sample(fk, fv, noise, cos_a, sin_a)


class ReleasedHead(ActionSampler):
    """The released Faster-WAM (docs/design.md §13): Lite KV-Fusion, per head a softmax over the layers of
    `lite_kv_fusion_logits [H, L_v, L_a]` in f32, cast to the cache's dtype, the mix of K and V
    per head, the 3D rotation undone on the mixed keys (retracted_1d; the action's position 0 has
    phase 1), then §5.3's block and sampler."""

    def __init__(self):
        super().__init__()
        self.logits = torch.nn.Parameter(torch.randn(HEADS, LAYERS, 1) * 0.1)

    def forward(self, k_cache, v_cache, noise, cos3, sin3, cos_a, sin_a):
        w = self.logits.float().softmax(dim=1)[..., 0].to(k_cache.dtype)  # [H, L_v]
        kc = k_cache.view(LAYERS, S, HEADS, HD)
        vc = v_cache.view(LAYERS, S, HEADS, HD)
        fk = torch.einsum("hl,lshd->shd", w, kc).reshape(S, HEADS * HD)
        fv = torch.einsum("hl,lshd->shd", w, vc).reshape(S, HEADS * HD)
        fk = apply_rope(fk, cos3, sin3, HEADS, conj=True)
        return self.sample(fk, fv, noise, cos_a, sin_a)


def median_ms(f, warmup=2, iters=7):
    with torch.inference_mode():
        for _ in range(warmup):
            f()
        t = []
        for _ in range(iters):
            s = time.perf_counter()
            f()
            t.append((time.perf_counter() - s) * 1e3)
    return statistics.median(t)


def torch_stages():
    out = {}
    cos3, sin3 = rope_tables(rope3d_angles(GRID, HD), HD)
    cos1v, sin1v = rope_tables(torch.zeros(S, HD // 2), HD)  # the conditioning frame: t = 0
    cosa, sina = rope_tables(rope1d_angles(HORIZON, HD), HD)
    for dtype, name in ((torch.float32, "f32"), (torch.bfloat16, "bf16"), (torch.float32, "int8")):
        # int8: every Linear quantized dynamically, the rest in f32.
        q = (lambda m: torch.ao.quantization.quantize_dynamic(m, {torch.nn.Linear}, dtype=torch.qint8)) if name == "int8" else (lambda m: m)  # noqa: E731
        block = q(Block(DIM, DIM, FFN, cross=True).to(dtype))
        x = torch.randn(S, DIM, dtype=dtype)
        t_mod = torch.randn(6, DIM, dtype=dtype) * 0.1
        ctx_kv = (torch.randn(CTX, DIM, dtype=dtype), torch.randn(CTX, DIM, dtype=dtype))
        c3, s3 = cos3.to(dtype), sin3.to(dtype)
        out[f"block {name}"] = median_ms(lambda: block(x, t_mod, c3, s3, HEADS, ctx_kv=ctx_kv))
        del block
        head = q(ActionHead().to(dtype))
        k_cache = torch.randn(LAYERS, S, DIM, dtype=dtype)
        v_cache = torch.randn(LAYERS, S, DIM, dtype=dtype)
        noise = torch.randn(HORIZON, ACTION, dtype=dtype)
        args = [t.to(dtype) for t in (cos3, sin3, cos1v, sin1v, cosa, sina)]
        out[f"action head {name}"] = median_ms(lambda: head(k_cache, v_cache, noise, *args))
        del head
        released = q(ReleasedHead().to(dtype))
        c3, s3, ca, sa = (t.to(dtype) for t in (cos3, sin3, cosa, sina))
        out[f"released head {name}"] = median_ms(lambda: released(k_cache, v_cache, noise, c3, s3, ca, sa))
        del released
    return out


def ours(wamctl):
    res = subprocess.run([wamctl, "bench", "peer"], capture_output=True, text=True, check=True)
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("{")][-1]
    return json.loads(line)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--wamctl", default="target/release/wamctl")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    theirs, mine = {}, {}
    for r in range(args.rounds):
        for k, v in torch_stages().items():
            theirs.setdefault(k, []).append(v)
        for k, v in ours(args.wamctl).items():
            mine.setdefault(k, []).append(v)
        print(f"round {r + 1}: pytorch {dict((k, round(v[-1], 2)) for k, v in theirs.items())}")
        print(f"round {r + 1}: ours    {dict((k, round(v[-1], 2)) for k, v in mine.items())}")
    print(f"\nmedians over {args.rounds} alternating rounds (ms), torch {torch.__version__}, 2 threads:")
    # The peer in its faster dtype on this CPU (without bf16 hardware PyTorch's bf16 is slower);
    # its int8 beside, as a figure of its own.
    for stage in ("block", "action head", "released head"):
        fastest = min(("f32", "bf16"), key=lambda p: statistics.median(theirs[f"{stage} {p}"]))
        tb = statistics.median(theirs[f"{stage} {fastest}"])
        for p in ("f32", "bf16", "int8"):
            t, o = statistics.median(theirs[f"{stage} {p}"]), statistics.median(mine[f"{stage} {p}"])
            print(
                f"  {stage:<14} {p:<5} pytorch {t:8.2f}   ours {o:8.2f}   ours / pytorch {fastest} {o / tb:5.2f}"
                f"   ours / pytorch {p} {o / t:5.2f}"
            )


if __name__ == "__main__":
    main()
