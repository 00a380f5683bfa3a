"""A streamable ("faststart") mp4 from the one OpenCV writes, for the cut-off video checks.

OpenCV's mp4 writer puts the index (the `moov` box, ISO/IEC 14496-12 Sec. 8.2.1) after the frames (`mdat`), so a
file cut anywhere is unreadable. Phones and `ffmpeg -movflags faststart` put it first: a file cut midway then
still holds decodable frames. `faststart` moves the index to the front in pure Python, as that ffmpeg flag does:
the index's chunk offsets (`stco`, `co64`, Sec. 8.7.5) are absolute file positions, so each grows by the index's
size.
"""
import struct

CONTAINER_BOXES = (b"moov", b"trak", b"mdia", b"minf", b"stbl")  # the boxes on the path to the chunk offsets
OFFSET_BOXES = {b"stco": (">I", 4), b"co64": (">Q", 8)}  # chunk offset box -> (struct format, bytes per entry)
FULL_BOX_HEADER = 4  # version and flags before a full box's fields (Sec. 4.2)


def boxes(raw, start, end):
    """Yield (type, position, header size, size) of the boxes in raw[start:end] (Sec. 4.2: 32-bit size, or 1
    then a 64-bit size, or 0: to the end)."""
    position = start
    while position + 8 <= end:
        size, kind = struct.unpack(">I4s", raw[position:position + 8])
        header = 8
        if size == 1:
            size, header = struct.unpack(">Q", raw[position + 8:position + 16])[0], 16
        elif size == 0:
            size = end - position
        yield kind, position, header, size
        position += size


def shift_chunk_offsets(moov, shift):
    """A copy of the moov box with every chunk offset increased by `shift` bytes."""
    moov = bytearray(moov)

    def walk(start, end):
        for kind, position, header, size in boxes(moov, start, end):
            if kind in CONTAINER_BOXES:
                walk(position + header, position + size)
            elif kind in OFFSET_BOXES:
                fmt, width = OFFSET_BOXES[kind]
                entries = position + header + FULL_BOX_HEADER + 4  # after the entry count
                count = struct.unpack(">I", moov[entries - 4:entries])[0]
                for at in range(entries, entries + count * width, width):
                    moov[at:at + width] = struct.pack(fmt, struct.unpack(fmt, moov[at:at + width])[0] + shift)
    walk(0, len(moov))
    return bytes(moov)


def faststart(raw):
    """The bytes of an mp4 with its moov box moved before the media data (an mp4 that has it first is returned
    as it is)."""
    top = [(kind, raw[position:position + size]) for kind, position, _, size in boxes(raw, 0, len(raw))]
    kinds = [kind for kind, _ in top]
    if b"moov" not in kinds or b"mdat" not in kinds:
        raise ValueError(f"not an mp4 with one index and media data: top-level boxes {kinds}")
    if kinds.index(b"moov") < kinds.index(b"mdat"):
        return raw
    moov = dict(top)[b"moov"]
    rest = [box for kind, box in top if kind != b"moov"]
    first = kinds.index(b"mdat")  # the boxes before the media data (ftyp, free) stay first
    return b"".join(rest[:first]) + shift_chunk_offsets(moov, len(moov)) + b"".join(rest[first:])
