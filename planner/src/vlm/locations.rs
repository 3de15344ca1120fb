//! PaliGemma's location tokens: a coordinate in an image is one of `bins` equal bins of its
//! side, written `<locNNNN>` (four digits, whatever the number of bins). A box is four tokens
//! `<y_min><x_min><y_max><x_max>` then its label, several boxes joined by ` ; `; a point is two,
//! `<y><x>`. Coordinates here are fractions of the image side, 0 at the top and left.

/// The bins the mixture uses by default: 64 over a 96 px image is 1.5 px a bin, a quarter of the
/// smallest object's width, where PaliGemma's 1024 would spread each bin's examples 16 times
/// thinner for precision the images do not have.
pub const DEFAULT_BINS: usize = 64;

/// A box as fractions of the image: `[y_min, x_min, y_max, x_max]`, PaliGemma's order.
pub type FracBox = [f64; 4];

pub fn token(bin: usize) -> String {
    format!("<loc{bin:04}>")
}

/// Every location token of `bins`, for the tokenizer.
pub fn tokens(bins: usize) -> Vec<String> {
    (0..bins).map(token).collect()
}

/// The bin of a coordinate (a fraction of the side; outside 0..1 is clamped).
pub fn bin(frac: f64, bins: usize) -> usize {
    ((frac.clamp(0.0, 1.0) * bins as f64) as usize).min(bins - 1)
}

/// A bin's centre, as a fraction of the side.
pub fn centre(bin: usize, bins: usize) -> f64 {
    (bin as f64 + 0.5) / bins as f64
}

pub fn encode_box(b: &FracBox, label: &str, bins: usize) -> String {
    let t: String = b.iter().map(|&c| token(bin(c, bins))).collect();
    format!("{t} {label}")
}

/// `[y, x]` as fractions.
pub fn encode_point(p: [f64; 2], bins: usize) -> String {
    format!("{}{}", token(bin(p[0], bins)), token(bin(p[1], bins)))
}

/// The location tokens at the start of `text` (spaces between them allowed, as a word-level
/// tokenizer decodes them), as bin centres, and the rest of the text.
fn leading(text: &str, bins: usize) -> (Vec<f64>, &str) {
    let mut rest = text.trim_start();
    let mut out = Vec::new();
    while let Some(after) = rest.strip_prefix("<loc") {
        let Some((digits, tail)) = after.split_once('>') else {
            break;
        };
        match digits.parse::<usize>() {
            Ok(b) if digits.len() == 4 && b < bins => out.push(centre(b, bins)),
            _ => break,
        }
        rest = tail.trim_start();
    }
    (out, rest)
}

/// The boxes of a detection answer, each with its label; entries that are not four location
/// tokens and a label are skipped (a model's malformed answer decodes to fewer boxes).
pub fn decode_boxes(answer: &str, bins: usize) -> Vec<(FracBox, String)> {
    answer
        .split(';')
        .filter_map(|part| {
            let (c, label) = leading(part, bins);
            (c.len() == 4).then(|| ([c[0], c[1], c[2], c[3]], label.trim().to_string()))
        })
        .collect()
}

/// The point of a pointing answer, `[y, x]` as fractions.
pub fn decode_point(answer: &str, bins: usize) -> Option<[f64; 2]> {
    let (c, rest) = leading(answer, bins);
    (c.len() == 2 && rest.trim().is_empty()).then(|| [c[0], c[1]])
}

/// Intersection over union of two boxes.
pub fn iou(a: &FracBox, b: &FracBox) -> f64 {
    let area = |b: &FracBox| (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0);
    let inter = [
        a[0].max(b[0]),
        a[1].max(b[1]),
        a[2].min(b[2]),
        a[3].min(b[3]),
    ];
    let i = area(&inter);
    let u = area(a) + area(b) - i;
    if u <= 0.0 {
        0.0
    } else {
        i / u
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_detection_answer_decodes_back_to_the_box_it_encodes() {
        let b = [0.10, 0.25, 0.42, 0.61];
        for bins in [16, DEFAULT_BINS, 1024] {
            let a = encode_box(&b, "blue cup", bins);
            let two = format!(
                "{a} ; {}",
                encode_box(&[0.0, 0.0, 1.0, 1.0], "dish bin", bins)
            );
            let got = decode_boxes(&two, bins);
            assert_eq!(got.len(), 2, "{two}");
            assert_eq!(got[0].1, "blue cup");
            assert_eq!(got[1].1, "dish bin");
            // Back to within half a bin of each coordinate.
            for (g, w) in got[0].0.iter().zip(b) {
                assert!(
                    (g - w).abs() <= 0.5 / bins as f64 + 1e-12,
                    "{bins}: {g} vs {w}"
                );
            }
            assert!(bins < 64 || iou(&got[0].0, &b) > 0.9);
        }
        assert_eq!(
            encode_box(&b, "blue cup", 64),
            "<loc0006><loc0016><loc0026><loc0039> blue cup"
        );
        // As a word-level tokenizer gives it back, spaces between tokens.
        let spaced = "<loc0006> <loc0016> <loc0026> <loc0039> blue cup";
        assert_eq!(
            decode_boxes(spaced, 64),
            decode_boxes(&encode_box(&b, "blue cup", 64), 64)
        );
    }

    #[test]
    fn points_round_trip_and_malformed_answers_decode_to_nothing() {
        let p = [0.33, 0.9];
        let got = decode_point(&encode_point(p, 64), 64).unwrap();
        assert!((got[0] - p[0]).abs() < 1.0 / 64.0 && (got[1] - p[1]).abs() < 1.0 / 64.0);
        assert_eq!(decode_point("<loc0010>", 64), None);
        assert_eq!(decode_point("<loc0010><loc0070>", 64), None, "bin past 64");
        assert_eq!(decode_point("blue cup", 64), None);
        assert!(decode_boxes("<loc0001><loc0002><loc0003> cup", 64).is_empty());
        assert!(decode_boxes("none", 64).is_empty());
        assert_eq!(bin(1.0, 64), 63);
        assert_eq!(bin(-0.2, 64), 0);
    }
}
