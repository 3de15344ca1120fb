"""PaliGemma's tokenizer.json from Gemma's: Gemma's 256 000 pieces, then 1024 location tokens
<loc0000>..<loc1023> (ids 256000..257023) and 128 segmentation tokens <seg000>..<seg127> (ids
257024..257151), as PaliGemma's vocabulary of 257 152 ends. They are added tokens that are not
special: a prompt that spells one gets its id, and decoding keeps it.

    python3 scripts/paligemma_tokenizer.py GEMMA_TOKENIZER_JSON OUT_TOKENIZER_JSON
"""

import json
import os
import sys

GEMMA_VOCAB = 256_000
LOCATIONS = 1024
SEGMENTS = 128


def main(src: str, out: str) -> None:
    with open(src, encoding="utf-8") as f:
        tok = json.load(f)
    vocab = tok["model"]["vocab"]
    if len(vocab) != GEMMA_VOCAB or max(vocab.values()) != GEMMA_VOCAB - 1:
        sys.exit(f"{src}: expected Gemma's {GEMMA_VOCAB} pieces, found {len(vocab)}")
    added = [t for t in tok["added_tokens"] if t["id"] < GEMMA_VOCAB]
    extra = [f"<loc{i:04d}>" for i in range(LOCATIONS)] + [f"<seg{i:03d}>" for i in range(SEGMENTS)]
    for i, content in enumerate(extra):
        added.append(
            {
                "id": GEMMA_VOCAB + i,
                "content": content,
                "single_word": False,
                "lstrip": False,
                "rstrip": False,
                "normalized": False,
                "special": False,
            }
        )
    tok["added_tokens"] = added
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(tok, f, ensure_ascii=False)
    os.replace(tmp, out)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
