#!/usr/bin/env python3
"""Rewrite candle-core 0.11.1's backward pass so a gradient is not first added to zeros.

Upstream, each gradient an op hands to one of its inputs goes through `GradStore::or_insert`,
which allocates a zero tensor the first time, then `sum = sum.add(&g)`: a memset and a full
add pass for every input of every op, ~15% of a small-preset training step on this CPU
(docs/perf.md). Here the first gradient is stored as it is (made contiguous, as the add made
it) and only later ones are added. Values are unchanged: 0 + g == g in IEEE arithmetic, bar
the sign of a zero.

Usage: patch_candle.py SRC_DIR (an unpacked candle-core-0.11.1 crate; edited in place).
The rewrite is by pattern, and it refuses to write anything unless every pattern matched the
number of times it did on 0.11.1, so a different candle cannot be half-patched silently.
"""
import re
import sys
from pathlib import Path

EXPECTED_SITES = 48

ACCUMULATE = '''
    /// pi0 patch: add `grad` to the gradient of `tensor`, or take it as that gradient when
    /// there is none yet, instead of adding it to a fresh tensor of zeros.
    fn accumulate(&mut self, tensor: &Tensor, grad: &Tensor) -> Result<()> {
        match self.0.entry(tensor.id()) {
            Entry::Occupied(entry) => {
                let sum = entry.into_mut();
                *sum = sum.add(grad)?;
            }
            Entry::Vacant(entry) => {
                entry.insert(grad.contiguous()?);
            }
        }
        Ok(())
    }
'''

# `let NAME = grads.or_insert(T)?;` directly followed by `*NAME = NAME.add(EXPR)?` (or `.sub`),
# the shape of nearly every site. Sites with code in between (rare ops: convolutions, gather,
# index_add, ...) keep upstream's zeros, which is correct, only slower.
SITE = re.compile(
    r"let (\w+) = grads\.or_insert\(([^()]+)\)\?;\n\s*\*\1 = \1\.(add|sub)\((.*)\)\?(;?)\n"
)
OR_INSERT_FN = re.compile(r"\n(    /// Get the gradient tensor associated with the given tensor, or, if it does not exist,\n)")


def rewrite(src: str) -> str:
    def site(m: re.Match) -> str:
        name, target, op, expr, semi = m.groups()
        # Broadcast sites size the gradient by the accumulator, which has the target's shape.
        expr = expr.replace(f"{name}.dims()", f"{target}.dims()")
        grad = expr if op == "add" else f"&({expr}).neg()?"
        return f"grads.accumulate({target}, {grad})?{semi}\n"

    out, n = SITE.subn(site, src)
    if n != EXPECTED_SITES:
        sys.exit(f"patch_candle: {n} gradient sites matched, expected {EXPECTED_SITES}: not candle-core 0.11.1?")
    out, n = OR_INSERT_FN.subn(lambda m: ACCUMULATE + "\n" + m.group(1), out, count=1)
    if n != 1:
        sys.exit("patch_candle: GradStore::or_insert not found: not candle-core 0.11.1?")
    return out


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit("usage: patch_candle.py SRC_DIR")
    path = Path(sys.argv[1]) / "src" / "backprop.rs"
    path.write_text(rewrite(path.read_text()))


if __name__ == "__main__":
    main()
