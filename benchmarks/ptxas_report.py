"""Registers, spills and local-memory traffic of the Mosaic GPU kernels a run compiled.

    MOSAIC_GPU_DUMP_PTXAS=1 MOSAIC_GPU_DUMP_SASS=1 MOSAIC_GPU_DUMP_TO=dump \\
      python benchmarks/wgmma_rollout_check.py --case 128,0,2000,smem ... > log.txt 2>&1
    python benchmarks/ptxas_report.py dump log.txt --out ptxas.json

Reads ptxas's verbose report (``Used N registers``, ``N bytes spill stores``) and the SASS
(cuobjdump's or nvdisasm's listing: counts of local loads and stores, ``LDL``/``STL``, which is
where spilled registers go; and of the ``WARPGROUP``/``HGMMA``/``QGMMA`` (fp8) and
``SETMAXNREG`` instructions, and of ``WARPGROUP.DEPBAR``, the waits for outstanding MMAs; and a
histogram of every opcode, ``MUFU``, ``F2FP``, ``STS``, ``FFMA``..., static counts: where a loop
body is unrolled, what a step issues), and ptxas's "Potential Performance Loss" lines (where it
serialises wgmma instructions, i.e. waits for each before the next), from every file given or
found under a directory given, in the order they appear, one row per compiled entry function.
Mosaic GPU writes the report to a file under MOSAIC_GPU_DUMP_TO (or to stdout without it), so
both the directory and the captured log are accepted.
"""

import argparse
import collections
import json
import os
import re
import sys

_ENTRY = re.compile(r"Compiling entry function '([^']+)' for '([^']+)'")
_FRAME = re.compile(r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads")
_USED = re.compile(r"Used (\d+) registers")
_SMEM = re.compile(r"(\d+) bytes smem")
_LOSS = re.compile(r"Potential Performance Loss:\s*(.*\S)")
_SASS_FN = re.compile(r"^\s*Function : (\S+)|^\.text\.(\S+):", re.M)   # cuobjdump | nvdisasm
_SECTION = re.compile(r"^//-{5,}", re.M)   # nvdisasm's next section (data after the code)
_SASS_OP = re.compile(r"/\*[0-9a-f]{4,}\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_]*)")
_SASS_COUNTS = {"local_loads": r"\bLDL(?:\.\S+)?\s", "local_stores": r"\bSTL(?:\.\S+)?\s",
                "wgmma": r"\b[HQ]GMMA\.", "wgmma_waits": r"\bWARPGROUP\.DEPBAR\b",
                "setmaxnreg": r"\bUSETMAXREG\b|\bSETMAXNREG\b",
                "instructions": r"/\*[0-9a-f]{4,}\*/"}


def parse_ptxas(text: str) -> list[dict]:
  """One dict per entry function in a ptxas ``-v`` report: name, arch, registers, stack frame
  and spill bytes (and shared memory where ptxas states it)."""
  rows, row = [], None
  for line in text.splitlines():
    m = _ENTRY.search(line)
    if m:
      row = {"function": m.group(1), "arch": m.group(2)}
      rows.append(row)
      continue
    if row is None:
      continue
    m = _FRAME.search(line)
    if m:
      row.update(stack_frame_bytes=int(m.group(1)), spill_store_bytes=int(m.group(2)),
                 spill_load_bytes=int(m.group(3)))
    m = _USED.search(line)
    if m:
      row["registers"] = int(m.group(1))
      m = _SMEM.search(line)
      if m:
        row["smem_bytes"] = int(m.group(1))
  return rows


def parse_sass(text: str) -> list[dict]:
  """One dict per ``Function :`` section of a SASS listing: counts of local loads and stores
  (spill traffic), warpgroup MMAs, register reallocations and instructions, and ``opcodes``:
  each opcode's count (its name before the first dot, the predicate dropped), most first."""
  starts = [(m.start(), m.group(1) or m.group(2)) for m in _SASS_FN.finditer(text)]
  rows = []
  for i, (at, name) in enumerate(starts):
    body = text[at:starts[i + 1][0] if i + 1 < len(starts) else len(text)]
    end = _SECTION.search(body)
    body = body[:end.start()] if end else body
    ops = collections.Counter(_SASS_OP.findall(body))
    rows.append({"function": name, **{k: len(re.findall(p, body)) for k, p in
                                      _SASS_COUNTS.items()},
                 "opcodes": dict(sorted(ops.items(), key=lambda kv: (-kv[1], kv[0])))})
  return rows


def parse_warnings(text: str) -> list[str]:
  """ptxas's "Potential Performance Loss" messages (e.g. wgmma serialised, and why)."""
  return [m.group(1) for m in _LOSS.finditer(text)]


def _files(paths):
  for p in paths:
    if os.path.isdir(p):
      for root, _, names in sorted(os.walk(p)):
        for n in sorted(names):
          yield os.path.join(root, n)
    elif os.path.exists(p):
      yield p


def report(paths) -> dict:
  """``{"ptxas": [...], "sass": [...], "warnings": [...]}`` over every file (or directory's
  files), each row with the file it came from."""
  out = {"ptxas": [], "sass": [], "warnings": []}
  for f in _files(paths):
    with open(f, errors="replace") as fh:
      text = fh.read()
    for key, parse in (("ptxas", parse_ptxas), ("sass", parse_sass)):
      out[key] += [{"file": os.path.basename(f), **r} for r in parse(text)]
    out["warnings"] += [{"file": os.path.basename(f), "message": m}
                        for m in parse_warnings(text)]
  return out


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("paths", nargs="+", help="dump directories and log files")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  rep = report(args.paths)
  if args.out:
    with open(args.out, "w") as f:
      json.dump(rep, f, indent=1)
  for r in rep["ptxas"]:
    print(f"{r['file']}: {r['function']} ({r['arch']}): {r.get('registers')} registers, "
          f"spill stores/loads {r.get('spill_store_bytes')}/{r.get('spill_load_bytes')} B, "
          f"stack {r.get('stack_frame_bytes')} B", file=sys.stderr)
  for r in rep["sass"]:
    print(f"{r['file']}: {r['function']}: {r['instructions']} instructions, LDL {r['local_loads']},"
          f" STL {r['local_stores']}, HGMMA {r['wgmma']}, DEPBAR {r['wgmma_waits']}, SETMAXNREG "
          f"{r['setmaxnreg']}; opcodes " + ", ".join(f"{k} {v}" for k, v in
                                                     list(r["opcodes"].items())[:16]),
          file=sys.stderr)
  for w in rep["warnings"]:
    print(f"{w['file']}: Potential Performance Loss: {w['message']}", file=sys.stderr)


if __name__ == "__main__":
  main()
