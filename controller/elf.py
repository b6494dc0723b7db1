"""Whether bytes are a whole ELF shared library for this machine, checked before the loader maps
them: dlopen of a truncated library does not fail, it crashes the process (SIGBUS on the pages
past the end of the file). Used on the cached native libraries and on the FMUs' binaries."""

from __future__ import annotations

import functools
import struct

ET_DYN = 3  # e_type of a shared object
PT_LOAD = 1  # a program header the loader maps


@functools.lru_cache(maxsize=1)
def machine() -> bytes | None:
    """ELF class, byte order and machine of this process (e_ident[4:6] + e_machine), or None."""
    try:
        with open("/proc/self/exe", "rb") as f:
            head = f.read(20)
    except OSError:
        return None
    return head[4:6] + head[18:20] if head[:4] == b"\x7fELF" else None


def problem(data: bytes) -> str | None:
    """Why `data` cannot be a whole shared library of this machine, or None: the ELF header, a
    shared object's type, this machine, and every table and loaded segment inside the file."""
    if len(data) < 52 or data[:4] != b"\x7fELF" or data[4] not in (1, 2) or data[5] not in (1, 2):
        return "not an ELF file"
    wide, order = data[4] == 2, "<" if data[5] == 1 else ">"
    if len(data) < (64 if wide else 52):
        return "cut off inside its ELF header"
    (e_type,) = struct.unpack_from(order + "H", data, 16)
    if e_type != ET_DYN:
        return "not a shared library"
    here = machine()
    if here is not None and data[4:6] + data[18:20] != here:
        return "built for another machine"
    if wide:
        phoff, shoff = struct.unpack_from(order + "QQ", data, 32)
        phentsize, phnum, shentsize, shnum = struct.unpack_from(order + "HHHH", data, 54)
    else:
        phoff, shoff = struct.unpack_from(order + "II", data, 28)
        phentsize, phnum, shentsize, shnum = struct.unpack_from(order + "HHHH", data, 42)
    size = len(data)
    if phoff + phnum * phentsize > size or (shoff and shoff + shnum * shentsize > size):
        return f"cut off ({size} bytes: its headers reach further)"
    for i in range(phnum):
        at = phoff + i * phentsize
        if wide:
            (p_type,) = struct.unpack_from(order + "I", data, at)
            (p_offset,) = struct.unpack_from(order + "Q", data, at + 8)
            (p_filesz,) = struct.unpack_from(order + "Q", data, at + 32)
        else:
            p_type, p_offset = struct.unpack_from(order + "II", data, at)
            (p_filesz,) = struct.unpack_from(order + "I", data, at + 16)
        if p_type == PT_LOAD and p_offset + p_filesz > size:
            return f"cut off ({size} bytes: a segment reaches byte {p_offset + p_filesz})"
    return None
