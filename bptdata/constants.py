"""Constants of the BPT token format and the reference preprocessing, in one place.

The defaults reproduce the stream that the BPT authors' released checkpoint reads:
7-bit coordinates (0..127), 8 blocks per axis, 16 offsets per axis inside a block.
"""

from __future__ import annotations

from dataclasses import dataclass

#: coordinate bits of the reference quantization (paper, section 3)
QUANT_BITS = 7
#: blocks per axis (the released code's ``block_size``)
BLOCK_SIZE = 8
#: offsets per axis inside a block (the released code's ``offset_size``)
OFFSET_SIZE = 16

#: the reference normalizes the bounding box to this half-extent before quantizing
NORMALIZE_SCALE = 0.95
#: added to the largest extent before dividing (as the reference does)
EXTENT_EPS = 1e-6
#: the coarse block used to order vertices in preprocessing has this many cells per axis
#: (``2 ** QUANT_BITS // SORT_CELL`` = 4 with the defaults)
SORT_CELL = 32

#: longest sequence kept for training (paper, section 4: context 9600)
MAX_TOKENS = 9600
#: surface points stored per mesh (paper, section 4)
NUM_POINTS = 50_000


@dataclass(frozen=True)
class Vocab:
    """Layout of the BPT vocabulary for a given block/offset split.

    With the defaults: block tokens ``[0, 512)``, offset tokens ``[512, 4608)``,
    patch-start block tokens ``[4608, 5120)``; ``size`` is 5120 and the model's
    special tokens start at ``size`` (EOS = 5120).
    """

    block_size: int = BLOCK_SIZE
    offset_size: int = OFFSET_SIZE

    @property
    def resolution(self) -> int:
        """Quantized values per axis (128 with the defaults)."""
        return self.block_size * self.offset_size

    @property
    def num_blocks(self) -> int:
        return self.block_size**3

    @property
    def num_offsets(self) -> int:
        return self.offset_size**3

    @property
    def block_start(self) -> int:
        return 0

    @property
    def offset_start(self) -> int:
        return self.num_blocks

    @property
    def patch_start(self) -> int:
        return self.num_blocks + self.num_offsets

    @property
    def size(self) -> int:
        return 2 * self.num_blocks + self.num_offsets

    @property
    def eos(self) -> int:
        return self.size


DEFAULT_VOCAB = Vocab()
VOCAB_SIZE = DEFAULT_VOCAB.size  # 5120
BLOCK_TOKENS = (0, DEFAULT_VOCAB.num_blocks)  # [0, 512)
OFFSET_TOKENS = (DEFAULT_VOCAB.offset_start, DEFAULT_VOCAB.patch_start)  # [512, 4608)
PATCH_TOKENS = (DEFAULT_VOCAB.patch_start, DEFAULT_VOCAB.size)  # [4608, 5120)
EOS = DEFAULT_VOCAB.eos  # 5120
