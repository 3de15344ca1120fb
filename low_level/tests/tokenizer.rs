//! PaliGemma's tokenizer as setup builds it from Gemma's: Gemma's ids for text, the location and
//! segmentation tokens at PaliGemma's ids, and the folder of a real-vocabulary checkpoint
//! without a tokenizer of its own tokenized with it.

use low_level::transforms::tokenize::{self, PromptTokenizer, PALIGEMMA_VOCAB};

fn installed() -> std::path::PathBuf {
    let p = tokenize::installed_paligemma();
    assert!(
        p.is_file(),
        "{} is missing: scripts/setup.sh builds it from Gemma's tokenizer",
        p.display()
    );
    p
}

fn ids(t: &tokenizers::Tokenizer, text: &str) -> Vec<u32> {
    t.encode(text, true).unwrap().get_ids().to_vec()
}

#[test]
fn paligemma_is_gemma_plus_its_location_and_segmentation_tokens() {
    let pali = tokenizers::Tokenizer::from_file(installed()).unwrap();
    let gemma = tokenizers::Tokenizer::from_file(
        installed()
            .parent()
            .unwrap()
            .join("../gemma/tokenizer.json"),
    )
    .unwrap();
    assert_eq!(pali.get_vocab_size(true), PALIGEMMA_VOCAB);
    assert_eq!(gemma.get_vocab_size(true), 256_000);
    for (token, id) in [
        ("<pad>", 0),
        ("<eos>", 1),
        ("<bos>", 2),
        ("<loc0000>", 256_000),
        ("<loc0512>", 256_512),
        ("<loc1023>", 257_023),
        ("<seg000>", 257_024),
        ("<seg127>", 257_151),
    ] {
        assert_eq!(pali.token_to_id(token), Some(id), "{token}");
    }
    // Text is tokenized as Gemma does it, "\n" is Gemma's 108, and a prompt that spells a
    // location token gets its one id.
    for prompt in [
        "pick up the blue cup\n",
        "bus the table\n",
        "Put the yellow bowl in the dish bin!\n",
    ] {
        assert_eq!(ids(&pali, prompt), ids(&gemma, prompt), "{prompt:?}");
        assert_eq!(ids(&pali, prompt)[0], 2, "<bos> first");
        assert_eq!(*ids(&pali, prompt).last().unwrap(), 108, "\\n last");
    }
    let located = ids(
        &pali,
        "detect blue cup\n<loc0100><loc0200><loc0300><loc0400> blue cup",
    );
    let locs: Vec<u32> = located.iter().copied().filter(|&i| i >= 256_000).collect();
    assert_eq!(locs, [256_100, 256_200, 256_300, 256_400]);
    let text = pali.decode(&located, true).unwrap();
    assert!(text.contains("<loc0100><loc0200>"), "{text:?}");
}

#[test]
fn a_real_vocabulary_checkpoint_without_a_tokenizer_gets_paligemmas() {
    let dir = tempfile::tempdir().unwrap();
    assert_eq!(
        tokenize::for_checkpoint(dir.path(), PALIGEMMA_VOCAB),
        Some(installed())
    );
    // The in-house word-level vocabularies need their own.
    assert_eq!(tokenize::for_checkpoint(dir.path(), 1000), None);
    std::fs::write(dir.path().join("tokenizer.json"), "{}").unwrap();
    assert_eq!(
        tokenize::for_checkpoint(dir.path(), PALIGEMMA_VOCAB),
        Some(dir.path().join("tokenizer.json"))
    );
    // π0's prompt: <bos>, the text, "\n", right-padded with <pad> (0) to the model's length.
    let t = PromptTokenizer::from_file(&installed(), 48).unwrap();
    let tokens = t.encode("pick up the blue cup").unwrap();
    let n = tokens.mask.iter().filter(|&&m| m).count();
    assert!(n > 3 && n < 12, "{n}");
    assert_eq!(tokens.ids[0], 2);
    assert_eq!(tokens.ids[n - 1], 108);
    assert!(tokens.ids[n..].iter().all(|&i| i == 0));
}

/// The ids and masks lerobot 0.6.1's π0 preprocessing (`Pi0NewLineProcessor`, then its
/// `TokenizerProcessorStep`: right padding, truncation) gave for the same tokenizer file and
/// prompts (`tools/make_tokenizer_fixture.py`, fixture `tests/data/paligemma_tokens.json`).
#[test]
fn prompts_tokenize_as_lerobots_preprocessing_tokenizes_them() {
    let fixture: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/data/paligemma_tokens.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let max_len = fixture["max_length"].as_u64().unwrap() as usize;
    let tok = PromptTokenizer::from_file(&installed(), max_len).unwrap();
    let cases = fixture["cases"].as_array().unwrap();
    assert!(cases.len() >= 10);
    let mut truncated = 0;
    for case in cases {
        let prompt = case["prompt"].as_str().unwrap();
        let want_ids: Vec<u32> = serde_json::from_value(case["ids"].clone()).unwrap();
        let want_mask: Vec<u8> = serde_json::from_value(case["mask"].clone()).unwrap();
        let got = tok.encode(prompt).unwrap();
        assert_eq!(got.ids, want_ids, "{prompt:?}");
        assert_eq!(
            got.mask,
            want_mask.iter().map(|&m| m == 1).collect::<Vec<_>>(),
            "{prompt:?}"
        );
        truncated += usize::from(tok.count(prompt).unwrap() > max_len);
    }
    assert_eq!(truncated, 1, "one prompt is longer than the budget");
}
