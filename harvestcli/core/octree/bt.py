"""OctoMap's binary `.bt` format: the node stream of `OccupancyOcTreeBase::writeBinary` / `readBinary`.

Max-likelihood states, pruned, 2 bits per child (child i at bits 2i, 2i+1 of a little-endian uint16), every
inner node's word depth first. Works on the leaves' sorted Morton codes and occupied flags; `tree.Octree.to_bt`
and `tree.read_bt` wrap it. The hierarchy follows from the sorted leaf codes by prefix shifts, with no Python
loop per node when writing.
"""

from __future__ import annotations

import re

import numpy as np

from harvestcli.core.errors import GeometryError, InputError
from harvestcli.core.octree.keys import TREE_DEPTH

BT_HEADER = "# Octomap OcTree binary file"

# child states in the binary stream (2 bits per child, child i at bits 2i, 2i+1 of a little-endian uint16)
_UNKNOWN, _FREE, _OCCUPIED, _INNER = 0, 1, 2, 3


def bt_nodes(codes: np.ndarray, occupied: np.ndarray, *, prune: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per depth 0..16: node codes and states (_FREE, _OCCUPIED or _INNER), pruned as OctoMap's prune()."""
    codes = np.asarray(codes).astype(np.uint64)
    states = np.where(occupied, _OCCUPIED, _FREE).astype(np.uint8)
    out_codes: list[np.ndarray] = [codes]
    out_states: list[np.ndarray] = [states]
    for depth in range(TREE_DEPTH - 1, -1, -1):
        child_codes, child_states = out_codes[0], out_states[0]
        parent = child_codes >> np.uint64(3)
        starts = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]]) if len(parent) else np.zeros(0, np.int64)
        p_codes = parent[starts]
        p_states = np.full(len(p_codes), _INNER, np.uint8)
        if prune and depth > 0 and len(p_codes):  # OctoMap never prunes the root
            n_children = np.diff(np.r_[starts, len(parent)])
            s_min = np.minimum.reduceat(child_states, starts)
            s_max = np.maximum.reduceat(child_states, starts)
            collapse = (n_children == 8) & (s_min == s_max) & (s_min != _INNER)
            if collapse.any():
                p_states[collapse] = s_min[collapse]
                drop = np.repeat(collapse, n_children)
                out_codes[0], out_states[0] = child_codes[~drop], child_states[~drop]
        out_codes.insert(0, p_codes)
        out_states.insert(0, p_states)
    return out_codes, out_states


def bt_node_count(codes: np.ndarray, occupied: np.ndarray, *, prune: bool = True) -> int:
    """Nodes the `.bt` stream holds (pruned as OctoMap's prune() unless `prune` is False)."""
    if not len(codes):
        return 0
    levels, _ = bt_nodes(codes, occupied, prune=prune)
    return int(sum(len(c) for c in levels))


def bt_data(codes: np.ndarray, occupied: np.ndarray, *, prune: bool = True) -> tuple[bytes, int]:
    """The binary node stream (every inner node's 16 child bits, depth first) and the node count."""
    if not len(codes):
        return b"", 0
    codes, states = bt_nodes(codes, occupied, prune=prune)
    inner_aligned, inner_depth, inner_bits = [], [], []
    for depth in range(TREE_DEPTH):
        child_codes, child_states = codes[depth + 1], states[depth + 1]
        parent_codes, parent_states = codes[depth], states[depth]
        inner = parent_states == _INNER
        if not inner.any():
            continue
        # every inner parent has children; children are sorted, so their parents are in order
        parent = child_codes >> np.uint64(3)
        starts = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]])
        child_idx = (child_codes & np.uint64(7)).astype(np.uint16)
        bits = child_states.astype(np.uint16) << (np.uint16(2) * child_idx)
        word = np.bitwise_or.reduceat(bits, starts)
        inner_codes = parent[starts]
        if len(inner_codes) != int(inner.sum()) or not np.array_equal(inner_codes, parent_codes[inner]):
            raise GeometryError("octree hierarchy is inconsistent")  # pragma: no cover - internal check
        inner_aligned.append(inner_codes << np.uint64(3 * (TREE_DEPTH - depth)))
        inner_depth.append(np.full(len(inner_codes), depth, np.int64))
        inner_bits.append(word)
    aligned = np.concatenate(inner_aligned)
    depth_arr = np.concatenate(inner_depth)
    words = np.concatenate(inner_bits)
    order = np.lexsort((depth_arr, aligned))  # pre-order: by left-aligned code, parents before children
    n_nodes = int(sum(len(c) for c in codes))
    return words[order].astype("<u2").tobytes(), n_nodes


def bt_bytes(codes: np.ndarray, occupied: np.ndarray, *, resolution_m: float, prune: bool = True) -> bytes:
    """OctoMap's `.bt` (what `OcTree::writeBinary` writes, after toMaxLikelihood and prune)."""
    data, n_nodes = bt_data(codes, occupied, prune=prune)
    header = (f"{BT_HEADER}\n# (feel free to add / change comments, but leave the first line as it is!)\n#\n"
              f"id OcTree\nsize {n_nodes}\nres {_cpp_double(resolution_m)}\ndata\n")
    return header.encode("ascii") + data


def _cpp_double(value: float) -> str:
    """A double as `std::ostream << double` prints it (6 significant digits, %g)."""
    return f"{value:g}"


def parse_bt(data: bytes, *, source: object = "octree.bt") -> tuple[float, np.ndarray, np.ndarray]:
    """Parse OctoMap's binary `.bt`: (resolution_m, sorted leaf codes at depth 16, occupied), pruned nodes expanded."""
    lines_end = data.find(b"\ndata\n")
    if not data.startswith(BT_HEADER.encode()) or lines_end < 0:
        raise InputError(source, f"not an OctoMap binary file: expected '{BT_HEADER}' ... 'data'")
    header = data[:lines_end].decode("ascii", errors="replace")
    fields = dict(re.findall(r"^(id|size|res)\s+(\S+)\s*$", header, flags=re.MULTILINE))
    if fields.get("id") != "OcTree":
        raise InputError(source, f"tree type {fields.get('id')!r} is not OcTree")
    try:
        size, res = int(fields["size"]), float(fields["res"])
    except (KeyError, ValueError):
        raise InputError(source, "header lacks a valid 'size' or 'res' line") from None
    body = np.frombuffer(data[lines_end + 6:], dtype="<u2") if size else np.zeros(0, "<u2")
    leaf_codes: list[np.ndarray] = []
    leaf_occ: list[np.ndarray] = []
    n_nodes = 1 if size else 0
    pos = 0
    stack = [(0, 0)] if size else []  # (code, depth) of inner nodes, in stream order
    while stack:
        code, depth = stack.pop()
        if pos >= len(body):
            raise InputError(source, "the node stream ends early")
        word = int(body[pos])
        pos += 1
        inner_children = []
        for i in range(8):
            s = (word >> (2 * i)) & 3
            if s == _UNKNOWN:
                continue
            n_nodes += 1
            child = (code << 3) | i
            if s == _INNER:
                if depth + 1 >= TREE_DEPTH:
                    raise InputError(source, "an inner node at the finest depth")
                inner_children.append((child, depth + 1))
            else:
                shift = 3 * (TREE_DEPTH - depth - 1)
                span = np.arange(1 << shift, dtype=np.uint64)
                leaf_codes.append((np.uint64(child) << np.uint64(shift)) + span)
                leaf_occ.append(np.full(len(span), s == _OCCUPIED))
        stack.extend(reversed(inner_children))
    if pos != len(body):
        raise InputError(source, f"{len(body) - pos} node words left after the tree")
    if n_nodes != size:
        raise InputError(source, f"header says {size} nodes, the stream holds {n_nodes}")
    codes = np.concatenate(leaf_codes) if leaf_codes else np.zeros(0, np.uint64)
    occ = np.concatenate(leaf_occ) if leaf_occ else np.zeros(0, bool)
    order = np.argsort(codes, kind="stable")
    return res, codes[order], occ[order]


__all__ = ["BT_HEADER", "bt_bytes", "bt_data", "bt_node_count", "bt_nodes", "parse_bt"]
