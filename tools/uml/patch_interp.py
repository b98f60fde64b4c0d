#!/usr/bin/env python3
"""Rewrite the ELF interpreter path (PT_INTERP) of a 64-bit little-endian ELF file.

Usage: patch_interp.py SRC DST NEW_INTERP

Writes a patched copy of SRC to DST. The new path must fit into the existing PT_INTERP
segment (for x86-64 that is 27 bytes plus the terminating NUL), since the segment is
patched in place and the rest is padded with NUL bytes. Used by tools/with-vcan0 to
run Debian testing's linux.uml (needs a newer glibc) through a private ld.so.
"""
import os
import struct
import sys

PT_INTERP = 3


def patch(src: str, dst: str, new_interp: str) -> str:
    with open(src, "rb") as f:
        data = bytearray(f.read())
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise SystemExit(f"{src}: not a 64-bit little-endian ELF file")
    e_phoff = struct.unpack_from("<Q", data, 0x20)[0]
    e_phentsize, e_phnum = struct.unpack_from("<HH", data, 0x36)
    for i in range(e_phnum):
        off = e_phoff + i * e_phentsize
        p_type = struct.unpack_from("<I", data, off)[0]
        if p_type != PT_INTERP:
            continue
        p_offset = struct.unpack_from("<Q", data, off + 8)[0]
        p_filesz = struct.unpack_from("<Q", data, off + 32)[0]
        old = bytes(data[p_offset:p_offset + p_filesz]).split(b"\0", 1)[0].decode()
        new = new_interp.encode()
        if len(new) + 1 > p_filesz:
            raise SystemExit(
                f"new interpreter path {new_interp!r} is {len(new)} bytes; at most "
                f"{p_filesz - 1} fit (old: {old!r})")
        data[p_offset:p_offset + p_filesz] = new + b"\0" * (p_filesz - len(new))
        tmp = f"{dst}.tmp{os.getpid()}"
        with open(tmp, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o755)
        os.replace(tmp, dst)
        return old
    raise SystemExit(f"{src}: no PT_INTERP segment")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    old = patch(sys.argv[1], sys.argv[2], sys.argv[3])
    print(f"{sys.argv[2]}: interpreter {old} -> {sys.argv[3]}", file=sys.stderr)
