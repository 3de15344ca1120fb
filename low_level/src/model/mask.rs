//! The π0 blockwise-causal attention mask and compacted positions, built on the host.
//!
//! Each token has a pad flag (valid or not) and an "ar" flag that opens a new block: token i
//! may attend token j iff `cumsum(ar)[j] <= cumsum(ar)[i]` and both are valid. With ar =
//! [0 .. 0 | 1 | 1 0 .. 0] this gives the paper's three blocks: [images + language]
//! (bidirectional), [state], [actions].

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::model::nn::MASK_VALUE;

/// Per-sample token flags, B rows of equal length.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenFlags {
    pub pad: Vec<Vec<bool>>,
    pub ar: Vec<Vec<bool>>,
}

impl TokenFlags {
    pub fn batch(&self) -> usize {
        self.pad.len()
    }
    pub fn len(&self) -> usize {
        self.pad.first().map_or(0, |r| r.len())
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Concatenates along the sequence (e.g. prefix then suffix).
    pub fn concat(&self, other: &TokenFlags) -> Result<TokenFlags> {
        if self.batch() != other.batch() {
            return Err(Error::Input(format!(
                "cannot join token flags of batch {} and {}",
                self.batch(),
                other.batch()
            )));
        }
        let join = |a: &[Vec<bool>], b: &[Vec<bool>]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| x.iter().chain(y).copied().collect())
                .collect()
        };
        Ok(TokenFlags {
            pad: join(&self.pad, &other.pad),
            ar: join(&self.ar, &other.ar),
        })
    }
}

fn cumsum(flags: &[bool]) -> Vec<i64> {
    let mut acc = 0i64;
    flags
        .iter()
        .map(|&f| {
            acc += f as i64;
            acc
        })
        .collect()
}

/// allowed[b][i][j] over one sequence, flattened (B, L, L).
pub fn block_mask(flags: &TokenFlags) -> Vec<bool> {
    let l = flags.len();
    let mut out = Vec::with_capacity(flags.batch() * l * l);
    for (pad, ar) in flags.pad.iter().zip(&flags.ar) {
        let c = cumsum(ar);
        for i in 0..l {
            for j in 0..l {
                out.push(c[j] <= c[i] && pad[i] && pad[j]);
            }
        }
    }
    out
}

/// Suffix queries over `[prefix ; suffix]` keys, flattened (B, Ls, Lp + Ls): the prefix part is
/// the prefix pad mask (every suffix token sees every valid prefix token), the suffix part is
/// the suffix's own block mask.
pub fn suffix_mask(prefix_pad: &[Vec<bool>], suffix: &TokenFlags) -> Vec<bool> {
    let ls = suffix.len();
    let own = block_mask(suffix);
    let mut out = Vec::new();
    for (b, pp) in prefix_pad.iter().enumerate() {
        for i in 0..ls {
            out.extend(pp.iter().copied());
            out.extend_from_slice(&own[(b * ls + i) * ls..(b * ls + i + 1) * ls]);
        }
    }
    out
}

/// `cumsum(pad) - 1`: padding does not advance the position.
pub fn positions(pad: &[Vec<bool>]) -> Vec<Vec<i64>> {
    pad.iter()
        .map(|row| cumsum(row).into_iter().map(|c| c - 1).collect())
        .collect()
}

/// Suffix positions continue after the valid prefix tokens: `sum(prefix_pad) + cumsum(pad) - 1`.
pub fn suffix_positions(prefix_pad: &[Vec<bool>], suffix_pad: &[Vec<bool>]) -> Vec<Vec<i64>> {
    prefix_pad
        .iter()
        .zip(suffix_pad)
        .map(|(pp, sp)| {
            let base = pp.iter().filter(|&&x| x).count() as i64;
            cumsum(sp).into_iter().map(|c| base + c - 1).collect()
        })
        .collect()
}

/// The additive form (B, 1, Lq, Lk): 0 where allowed, the finite `MASK_VALUE` elsewhere.
pub fn additive(allowed: &[bool], b: usize, lq: usize, lk: usize, dev: &Device) -> Result<Tensor> {
    if allowed.len() != b * lq * lk {
        return Err(Error::Input(format!(
            "mask has {} entries, expected {b}x{lq}x{lk}",
            allowed.len()
        )));
    }
    let v: Vec<f32> = allowed
        .iter()
        .map(|&a| if a { 0.0 } else { MASK_VALUE })
        .collect();
    Ok(Tensor::from_vec(v, (b, 1, lq, lk), dev)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flags(pad: &[&[u8]], ar: &[&[u8]]) -> TokenFlags {
        let c = |rows: &[&[u8]]| {
            rows.iter()
                .map(|r| r.iter().map(|&x| x == 1).collect())
                .collect()
        };
        TokenFlags {
            pad: c(pad),
            ar: c(ar),
        }
    }

    #[test]
    fn padded_prompt_is_invisible_and_does_not_advance_positions() {
        // 2 image tokens, 3 language slots of which the last is padding.
        let f = flags(&[&[1, 1, 1, 1, 0]], &[&[0, 0, 0, 0, 0]]);
        let m = block_mask(&f);
        for i in 0..5 {
            for j in 0..5 {
                let expect = i < 4 && j < 4;
                assert_eq!(m[i * 5 + j], expect, "allowed[{i}][{j}]");
            }
        }
        assert_eq!(positions(&f.pad), vec![vec![0, 1, 2, 3, 3]]);
    }

    #[test]
    fn missing_camera_is_masked_and_positions_compact() {
        // camera 0 (2 tokens) missing, camera 1 (2 tokens) present, 1 language token.
        let f = flags(&[&[0, 0, 1, 1, 1]], &[&[0, 0, 0, 0, 0]]);
        let m = block_mask(&f);
        for i in 0..5 {
            for j in 0..5 {
                assert_eq!(m[i * 5 + j], i >= 2 && j >= 2, "allowed[{i}][{j}]");
            }
        }
        assert_eq!(positions(&f.pad), vec![vec![-1, -1, 0, 1, 2]]);
    }

    #[test]
    fn three_blocks_prefix_state_actions() {
        // prefix 2 tokens, state, 2 actions.
        let f = flags(&[&[1, 1, 1, 1, 1]], &[&[0, 0, 1, 1, 0]]);
        let m = block_mask(&f);
        let row = |i: usize| -> Vec<bool> { m[i * 5..(i + 1) * 5].to_vec() };
        assert_eq!(row(0), vec![true, true, false, false, false]);
        assert_eq!(row(2), vec![true, true, true, false, false]);
        assert_eq!(row(3), vec![true; 5]);
        assert_eq!(row(4), vec![true; 5]);

        let suffix = flags(&[&[1, 1, 1]], &[&[1, 1, 0]]);
        let sm = suffix_mask(&[vec![true, false]], &suffix);
        assert_eq!(sm.len(), 3 * 5);
        assert_eq!(&sm[0..5], &[true, false, true, false, false]);
        assert_eq!(&sm[5..10], &[true, false, true, true, true]);
        assert_eq!(
            suffix_positions(&[vec![true, false]], &suffix.pad),
            vec![vec![1, 2, 3]]
        );
    }

    #[test]
    fn additive_mask_is_finite() {
        let t = additive(&[true, false], 1, 1, 2, &Device::Cpu).unwrap();
        let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(v[0], 0.0);
        assert!(v[1].is_finite() && v[1] < -1e38);
    }
}
