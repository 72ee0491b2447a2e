"""Batch-size buckets: a batch padded to one of a few sizes, so that a few compiled programs serve
every batch size (the frame renderer, NavCLIP's embeddings, the learned speaker's decoding)."""

from __future__ import annotations


def padded_size(n: int, chunk: int) -> int:
    """The padded batch size for n items: `chunk`, or the power of two >= n below it (so a few
    compiled shapes serve every size)."""
    return chunk if n >= chunk else min(chunk, 1 << max(n - 1, 0).bit_length())
