//! The grounding loss: a question that names an object in view (detect, point, name) asks the
//! prompt's last token, the one that writes the answer's first token, to pick out the image
//! token whose patch holds the object's centre, among its camera's tokens, by the dot product
//! of their decoder outputs. The answer's few location tokens teach the decoder slowly to bind
//! the words of a name to the tokens of the object in the image; this supervises that binding
//! on every such question, the way detection models match phrases to regions. It adds no
//! weights, so the checkpoint keeps PaliGemma's layout and π0 takes it as it is.

use candle_core::{Tensor, D};
use low_level::model::nn::Mode;

use super::model::{Vlm, VlmInputs};
use super::Result;

/// A batch's training losses.
pub struct Losses {
    /// Next-token cross-entropy of the answers.
    pub answer: Tensor,
    /// The grounding loss, where the batch has questions naming an object in view.
    pub grounding: Option<Tensor>,
}

/// The grounding scores of K examples of a batch.
struct GroundingScores {
    /// (K, tokens per camera): each image token of the referent's camera.
    logits: Tensor,
    /// The referent's token within its camera.
    targets: Vec<u32>,
    /// The examples' rows in the batch.
    rows: Vec<usize>,
}

impl Vlm {
    /// The answer's loss ([`loss`](Self::loss)) and, where the batch has questions naming an
    /// object in view, the grounding loss: the mean cross-entropy of picking each one's
    /// referent among its camera's image tokens, the scores scaled by 1 / sqrt(width) as
    /// attention's are.
    pub fn losses(&self, inputs: &VlmInputs, mode: Mode) -> Result<Losses> {
        let (img, text) = self.forward_all(inputs, mode)?;
        let grounding = match self.grounding_logits(&img, &text, inputs)? {
            Some(g) => {
                let logp = candle_nn::ops::log_softmax(&g.logits, D::Minus1)?;
                let k = g.targets.len();
                let t = Tensor::from_vec(g.targets, (k, 1), self.device())?;
                Some((logp.gather(&t, 1)?.sum_all()? * (-1.0 / k as f64))?)
            }
            None => None,
        };
        Ok(Losses {
            answer: self.answer_loss(&text, inputs)?,
            grounding,
        })
    }

    /// A copy whose decoder stops after its first `layers` layers, the final norm kept: where in
    /// the depth a binding is made, read by [`grounded`](Self::grounded) on the shorter stack.
    /// π0's expert reads the backbone's keys and values at every layer, so a binding made in
    /// the early layers is one it can attend to. The copy's answers mean nothing.
    pub fn first_layers(&self, layers: usize) -> Result<Vlm> {
        let depth = self.decoder.layers.len();
        if layers == 0 || layers > depth {
            return Err(super::VlmError::Config(format!(
                "the decoder has {depth} layers: cannot stop after {layers}"
            )));
        }
        let mut v = self.clone();
        v.decoder.layers.truncate(layers);
        Ok(v)
    }

    /// Per example, the image token the grounding scores pick (counted as in
    /// [`VlmInputs::referents`]), for the examples that have a referent.
    pub fn grounded(&self, inputs: &VlmInputs) -> Result<Vec<Option<usize>>> {
        let (img, text) = self.forward_all(inputs, Mode::Infer)?;
        let mut out = vec![None; inputs.referents.len()];
        if let Some(g) = self.grounding_logits(&img, &text, inputs)? {
            let picked = g.logits.argmax(D::Minus1)?.to_vec1::<u32>()?;
            let per_camera = img.dim(1)? / self.cfg.cameras.len().max(1);
            for (r, p) in g.rows.into_iter().zip(picked) {
                let camera = inputs.referents[r].unwrap_or(0) / per_camera;
                out[r] = Some(camera * per_camera + p as usize);
            }
        }
        Ok(out)
    }

    /// The grounding scores of the examples that have a referent and a prompt.
    fn grounding_logits(
        &self,
        img: &Tensor,
        text: &Tensor,
        inputs: &VlmInputs,
    ) -> Result<Option<GroundingScores>> {
        let (b, n_img, w) = img.dims3()?;
        let l = text.dim(1)?;
        let per_camera = n_img / self.cfg.cameras.len().max(1);
        let (mut queries, mut blocks, mut targets, mut kept) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in 0..b {
            let (Some(t), Some(first)) = (
                inputs.referents[r],
                inputs.is_target[r].iter().position(|&v| v),
            ) else {
                continue;
            };
            if first == 0 || t >= n_img || per_camera == 0 {
                continue;
            }
            queries.push((r * l + first - 1) as u32);
            blocks.push((r * n_img + t / per_camera * per_camera) as u32);
            targets.push((t % per_camera) as u32);
            kept.push(r);
        }
        if targets.is_empty() {
            return Ok(None);
        }
        let k = targets.len();
        let q = text
            .reshape((b * l, w))?
            .index_select(&Tensor::from_vec(queries, k, self.device())?, 0)?;
        // Each example's camera's block of image tokens: its first token's row, then the rest.
        let rows: Vec<u32> = blocks
            .iter()
            .flat_map(|&s| s..s + per_camera as u32)
            .collect();
        let keys = img
            .reshape((b * n_img, w))?
            .index_select(&Tensor::from_vec(rows, k * per_camera, self.device())?, 0)?
            .reshape((k, per_camera, w))?;
        let logits = (keys.matmul(&q.unsqueeze(2)?)?.squeeze(2)? / (w as f64).sqrt())?;
        Ok(Some(GroundingScores {
            logits,
            targets,
            rows: kept,
        }))
    }
}
