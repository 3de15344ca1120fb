"""Token ids lerobot 0.6.1's π0 preprocessing gives for a set of prompts, with the PaliGemma
tokenizer `scripts/setup.sh` builds (third_party/tokenizers/paligemma/tokenizer.json): its
`Pi0NewLineProcessor` then its `TokenizerProcessorStep` (right padding to `max_length`,
truncation), as `make_pi0_pre_post_processors` chains them. Writes the fixture that
`low_level/tests/tokenizer.rs` compares this project's tokenization with.

    .venv-lerobot/bin/python tools/make_tokenizer_fixture.py OUT.json [--max-length 32]

Offline: the tokenizer is the file, handed to the step as a transformers tokenizer (lerobot's
own default names `google/paligemma-3b-pt-224` on the hub, which is not reachable here), with
PaliGemma's `<pad>` as the pad token. The venv comes from `scripts/lerobot-venv.sh`.
"""

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from transformers import PreTrainedTokenizerFast  # noqa: E402

from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor  # noqa: E402
from lerobot.processor import TokenizerProcessorStep  # noqa: E402
from lerobot.processor.converters import create_transition  # noqa: E402
from lerobot.lerobot_types import TransitionKey  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PROMPTS = [
    "bus the table",
    "set the table",
    "bag the groceries",
    "pick up the blue cup",
    "put the blue cup in the dish bin",
    "put the yellow chip bag in the grocery bag",
    "pick up the red plate\n",
    "Pick up the BLUE cup, then put it in the bin!",
    "move 3.5 cm left; rotate 90°",
    "détecte la tasse bleue",
    "detect <loc0123><loc0456> blue cup",
    "  leading and trailing spaces  ",
    "a prompt long enough that the tokenizer step has to cut it at the model's token budget, "
    "which it does from the right as lerobot truncates, keeping the first pieces and the bos",
]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--max-length", type=int, default=32)
    ap.add_argument("--tokenizer", type=Path, default=ROOT / "third_party/tokenizers/paligemma/tokenizer.json")
    a = ap.parse_args()
    tok = PreTrainedTokenizerFast(tokenizer_file=str(a.tokenizer), pad_token="<pad>", bos_token="<bos>", eos_token="<eos>", unk_token="<unk>")
    newline = Pi0NewLineProcessor()
    step = TokenizerProcessorStep(tokenizer=tok, max_length=a.max_length, padding_side="right", padding="max_length")
    cases = []
    for prompt in PROMPTS:
        t = create_transition(observation={"observation.state": torch.zeros(1, 7)}, complementary_data={"task": prompt})
        t = step(newline(t))
        obs = t[TransitionKey.OBSERVATION]
        ids = obs["observation.language.tokens"].reshape(-1).tolist()
        mask = obs["observation.language.attention_mask"].reshape(-1).int().tolist()
        cases.append({"prompt": prompt, "ids": ids, "mask": mask})
    a.out.write_text(
        json.dumps(
            {
                "made_with": "lerobot 0.6.1 Pi0NewLineProcessor + TokenizerProcessorStep",
                "tokenizer": "third_party/tokenizers/paligemma/tokenizer.json (scripts/setup.sh)",
                "max_length": a.max_length,
                "cases": cases,
            },
            indent=1,
            ensure_ascii=False,
        )
        + "\n"
    )
    print(f"{len(cases)} prompts -> {a.out}")


if __name__ == "__main__":
    main()
