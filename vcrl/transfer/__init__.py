"""Task transfer (the paper's Section 6.4): a library of trained room subsystems, reused where proved."""

from vcrl.transfer.library import Library, LibraryEntry, LibraryError
from vcrl.transfer.sequence import TransferError, TransferSequence, load_sequence, open_record, run_transfer

__all__ = [
    "Library",
    "LibraryEntry",
    "LibraryError",
    "TransferError",
    "TransferSequence",
    "load_sequence",
    "open_record",
    "run_transfer",
]
