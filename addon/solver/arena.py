"""Memory kept from one solve to the next for the arrays an on-the-fly solve
makes afresh in every refinement round.

Those arrays grow round by round, so the allocator seldom has a freed block
large enough and maps fresh pages for them, which the kernel zeroes on first
touch, one page fault per 4 KB: a 32K sphere's solve took 8.6-14K faults and
45-184 ms of system time on two threads (with glibc told to keep freed
memory, 1-663 faults and 0-4 ms, and the solve 374-389 against 447-454 ms;
docs/design.md, Modes). Kept memory faults once, in the first solve.
"""

import numpy as np

_ALIGN = 64


class Arena:
    """A round's arrays, carved one after the other from one kept block
    (``local``; ``release`` frees those since a ``mark``), and named
    buffers for arrays that outlive their round (``take``). Holds what the
    largest round needed at once."""

    def __init__(self):
        self._buffers = {}
        self._block = np.empty(0, np.uint8)
        self._used = 0
        self._need = 0

    def take(self, name, shape, dtype):
        """An array of ``shape`` and ``dtype`` over the buffer ``name``,
        contents undefined (``np.empty``), valid until the next ``take`` of
        that name; the buffer grows to the request when it is too small."""
        size = _size(shape, dtype)
        buf = self._buffers.get(name)
        if buf is None or buf.size < size + _ALIGN:
            buf = self._buffers[name] = np.empty(size + _ALIGN, np.uint8)
        return _view(buf, 0, shape, dtype)

    def zeros(self, name, shape, dtype):
        """``take``, zeroed."""
        out = self.take(name, shape, dtype)
        out.fill(0)
        return out

    def local(self, shape, dtype):
        """An array of ``shape`` and ``dtype``, contents undefined, valid
        until ``release``: the next bytes of the block, or, past its end,
        fresh memory (and the block grows to the round's need at its
        ``release``)."""
        size = _size(shape, dtype) + _ALIGN
        at, self._used = self._used, self._used + size
        self._need = max(self._need, self._used)
        if self._used > self._block.size:
            return _view(np.empty(size, np.uint8), 0, shape, dtype)
        return _view(self._block, at, shape, dtype)

    def mark(self):
        """Where the next ``local`` array begins, for ``release``."""
        return self._used

    def release(self, mark=0):
        """The ``local`` arrays made since ``mark`` (0: all of them) are
        free again."""
        self._used = mark
        if mark == 0 and self._need > self._block.size:
            self._block = np.empty(self._need, np.uint8)

    @property
    def nbytes(self):
        """Bytes kept."""
        return self._block.nbytes + sum(buf.nbytes for buf in self._buffers.values())


def _size(shape, dtype):
    return int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize


def _view(buf, start, shape, dtype):
    """``shape`` of ``dtype`` from ``buf`` (uint8) at the first 64-byte
    boundary from ``start``."""
    at = start + (-(buf.ctypes.data + start) % _ALIGN)
    return buf[at : at + _size(shape, dtype)].view(dtype).reshape(shape)


class Fresh:
    """``Arena``'s interface over fresh memory every time (``np.empty``,
    ``np.zeros``): what callers without kept buffers pass."""

    nbytes = 0

    def take(self, name, shape, dtype):
        return np.empty(shape, dtype)

    def zeros(self, name, shape, dtype):
        return np.zeros(shape, dtype)

    def local(self, shape, dtype):
        return np.empty(shape, dtype)

    def mark(self):
        return 0

    def release(self, mark=0):
        pass


FRESH = Fresh()
