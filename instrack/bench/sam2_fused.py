"""SAM 2 at a CPU's speed: its memory attention in bfloat16, its memory kept for reuse.

Almost all of SAM 2's tracking time is the memory attention: at every frame it visits, 4,096
image tokens attend to the memory bank (up to seven frames of 4,096 tokens, plus object
pointers) in each of four layers. PyTorch's CPU ``scaled_dot_product_attention`` runs that at
about fp32 matmul speed even on bfloat16 inputs, while a bfloat16 matmul (oneDNN, AVX512_BF16
or AMX) is about three times faster. :func:`install` gives the memory attention's
``RoPEAttention`` modules a forward that:

* projects and rotates queries and keys exactly as SAM 2 does (its ``apply_rotary_enc``);
* computes ``softmax(q k^T / sqrt(d)) v`` :data:`CHUNK` queries at a time with two bfloat16
  matmuls (the scores of one chunk at once, ``CHUNK x keys``; softmax in fp32 inside);
* attends over the memory's 64 channels rather than their 256-channel projection when the
  layer has one head: with ``V = x W^T + b`` and each row of the attention summing to one,
  ``A V = (A x) W^T + b``, so the value projection is applied after the attention, on 4,096
  rows instead of the memory's ~29,000, and the second matmul is four times smaller;
* remembers the first layer's self-attention per frame: its input is the frame's image
  features alone (the memory enters at the cross-attention after it), so every prompt tracked
  over a frame asks it the same question. :class:`Memo` returns the stored answer only when
  the inputs are equal element for element (``torch.equal``), so it is the answer computed again.

:func:`keep_freed_memory` is the other CPU cost: SAM 2 allocates and frees tens of MB per
operation, and glibc hands every such block back to the kernel and faults it in again on the
next frame (an eighth of the process's time was the kernel's, before).

Same arithmetic, fewer and faster operations: in float32 the forward reproduces SAM 2's
module to float rounding (``tests/test_trackers.py``). It is installed only when the model runs in
bfloat16 on a CPU (:class:`instrack.bench.sam2.SAM2`, ``--sam2-dtype``; a GPU's flash attention
is faster than this), where the rest of the model runs under ``torch.autocast`` as Meta's
README runs the video predictor.
"""

from __future__ import annotations

import math
from functools import lru_cache

#: queries whose scores are held at once (a chunk's scores: CHUNK x ~29,000 keys in bfloat16,
#: about 30 MB); 512 measured fastest of 256 / 512 / 1024 on this machine
CHUNK = 512


def attend(q, k, v, dtype, chunk: int = CHUNK):
    """``softmax(q k^T / sqrt(d)) v`` over the last two dimensions, computed in ``dtype``
    ``chunk`` queries at a time; the result in ``dtype``."""
    import torch

    q = (q.float() * q.shape[-1] ** -0.5).to(dtype)
    kt, v = k.to(dtype).transpose(-1, -2), v.to(dtype)
    out = torch.empty(q.shape[:-1] + (v.shape[-1],), dtype=dtype, device=q.device)
    for i in range(0, q.shape[-2], chunk):
        scores = torch.matmul(q[..., i:i + chunk, :], kt)
        torch.matmul(torch.softmax(scores, -1), v, out=out[..., i:i + chunk, :])
    return out


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed blocks for reuse: blocks up to 32 MB from the heap rather
    than fresh mappings (``M_MMAP_THRESHOLD``, glibc's ceiling), up to 1 GB of free heap kept
    rather than trimmed (``M_TRIM_THRESHOLD``), the heap grown 64 MB at a time
    (``M_TOP_PAD``). Process-wide and harmless to results; whether it applied (False off
    glibc)."""
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3  # <malloc.h>
    settings = ((m_mmap_threshold, 32 << 20), (m_trim_threshold, 1 << 30), (m_top_pad, 64 << 20))
    return all(libc.mallopt(option, value) == 1 for option, value in settings)


class Memo:
    """Outputs of a module by its inputs, for up to ``size`` inputs (the oldest dropped): found
    by a cheap fingerprint, returned only when every input tensor is equal to the stored one."""

    def __init__(self, size: int = 64):
        self.size, self.entries = size, {}

    @staticmethod
    def fingerprint(tensors) -> tuple:
        return tuple((tuple(t.shape), t.dtype, float(t.flatten()[::101].float().sum()))
                     for t in tensors)

    def get(self, tensors):
        import torch

        hit = self.entries.get(self.fingerprint(tensors))
        if hit is not None and all(torch.equal(a, b) for a, b in zip(hit[0], tensors)):
            return hit[1]
        return None

    def put(self, tensors, out) -> None:
        if len(self.entries) >= self.size:
            del self.entries[next(iter(self.entries))]
        self.entries[self.fingerprint(tensors)] = (tuple(t.clone() for t in tensors), out)


@lru_cache(maxsize=None)
def fused_class():
    """The ``RoPEAttention`` subclass with the fused forward (made on first use: sam2 is an
    optional extra)."""
    from sam2.modeling.position_encoding import apply_rotary_enc
    from sam2.modeling.sam.transformer import RoPEAttention

    class FusedRoPEAttention(RoPEAttention):
        """SAM 2's rotary attention, its attention computed by :func:`attend` in
        ``compute_dtype`` (the module docstring)."""

        compute_dtype = None  # set by install()
        memo = None  # a Memo on the first layer's self-attention (install())

        def forward(self, q, k, v, num_k_exclude_rope: int = 0):
            if self.memo is None:
                return self.attention(q, k, v, num_k_exclude_rope)
            inputs = (q, v) if q is k else (q, k, v)
            out = self.memo.get(inputs)
            if out is None:
                out = self.attention(q, k, v, num_k_exclude_rope)
                self.memo.put(inputs, out)
            return out

        def attention(self, q, k, v, num_k_exclude_rope: int = 0):
            q, k = self.q_proj(q), self.k_proj(k)
            late_v = self.num_heads == 1 and self.v_proj.in_features < self.v_proj.out_features
            if not late_v:
                v = self.v_proj(v)
            q = self._separate_heads(q, self.num_heads)
            k = self._separate_heads(k, self.num_heads)
            v = self._separate_heads(v, 1 if late_v else self.num_heads)
            side = math.sqrt(q.shape[-2])
            self.freqs_cis = self.freqs_cis.to(q.device)
            if self.freqs_cis.shape[0] != q.shape[-2]:
                self.freqs_cis = self.compute_cis(end_x=side, end_y=side).to(q.device)
            if q.shape[-2] != k.shape[-2]:
                assert self.rope_k_repeat
            n_rope = k.size(-2) - num_k_exclude_rope
            q, k[:, :, :n_rope] = apply_rotary_enc(q, k[:, :, :n_rope], freqs_cis=self.freqs_cis,
                                                   repeat_freqs_k=self.rope_k_repeat)
            out = self._recombine_heads(attend(q, k, v, self.compute_dtype).to(q.dtype))
            return self.out_proj(self.v_proj(out) if late_v else out)

    return FusedRoPEAttention


def install(model, dtype) -> int:
    """Give ``model``'s memory-attention ``RoPEAttention`` modules the fused forward, computing
    in ``dtype``; the modules changed (their weights are untouched)."""
    from sam2.modeling.sam.transformer import RoPEAttention

    fused, n = fused_class(), 0
    for depth, layer in enumerate(model.memory_attention.layers):
        for module in (layer.self_attn, layer.cross_attn_image):
            if type(module) in (RoPEAttention, fused):
                module.__class__ = fused
                module.compute_dtype = dtype
                module.memo = Memo() if depth == 0 and module is layer.self_attn else None
                n += 1
    return n
