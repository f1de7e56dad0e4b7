"""Versioned HDF5 shards with a manifest: the one store every label type is written to.

See docs/format.md for the layout. ``writer`` writes one shard atomically, ``builder`` turns a list
of work units into shards (resumable, byte-identical for the same seed), ``reader`` gives random
access to pairs, ``clips`` reads one clip's metadata (:class:`~endomix.shards.clips.ClipMeta`) and
arrays by name for reports and exports, ``verify`` checks checksums and schema.
"""

from endomix.shards.clips import ClipMeta, iter_clip_meta, read_clip_meta
from endomix.shards.format import SCHEMA_VERSION, ClipRecord, PairSample
from endomix.shards.reader import ShardDataset
from endomix.shards.writer import ShardWriter

__all__ = ["SCHEMA_VERSION", "ClipMeta", "ClipRecord", "PairSample", "ShardDataset", "ShardWriter", "iter_clip_meta",
           "read_clip_meta"]
