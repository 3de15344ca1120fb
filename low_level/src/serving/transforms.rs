//! Per-robot input transforms, as openpi's `policies/*_policy.py`: which keys of an observation
//! dict hold which camera, the state and the prompt, and how images are laid out. Cameras go to
//! the model's camera slots in order (ALOHA's by name when the model's cameras are named
//! `cam_*`, as lerobot's ALOHA checkpoints are); a slot with no image is masked by the policy.
//!
//! | robot | images | state | prompt |
//! | --- | --- | --- | --- |
//! | `libero` | `observation/image`, `observation/wrist_image`: HxWx3 uint8 | `observation/state` | `prompt` |
//! | `aloha` | `images` = {`cam_high`, `cam_left_wrist`, `cam_right_wrist`}: 3xHxW uint8 | `state` | `prompt` |
//! | `native` | `images` = {model camera name: HxWx3 uint8} | `state` | `prompt` |
//!
//! What each value may hold, checked before the policy sees it:
//! - images: uint8 (any value), or float16/32/64 in [0, 1], converted as openpi does (x255 to
//!   uint8); a float image with a value outside [0, 1] (a 0-255 image sent as floats, or
//!   [-1, 1] model inputs) or a NaN/infinite one is refused with its key. Each side is
//!   [`MIN_SIDE`] to [`MAX_SIDE`] pixels.
//! - state: finite numbers.
//! - prompt: a non-empty string (π0 conditions every chunk on it).
//! - noise (optional, any layout): the flow's starting point, as lerobot's
//!   `predict_action_chunk(batch, noise=...)` and openpi's `Policy.infer(obs, noise=...)` take
//!   it: float16/32/64, shape `[action_horizon, max_action_dim]` (or with a leading 1), finite,
//!   in the model's normalised action space. The same noise gives the same chunk, so parity with
//!   another implementation can be checked exactly ([`take_noise`]).
//!
//! A model camera the observation has no image for is masked by the policy; the server
//! reports it in its reply ([`missing_cameras`]).
//! ALOHA's joint-sign and gripper conversions (openpi's `adapt_to_pi`) are not applied: a
//! checkpoint served for ALOHA must have been trained on the raw ALOHA convention.

use std::collections::BTreeMap;
use std::str::FromStr;

use super::numpy::{Dtype, Item, NdArray};
use crate::policy::Observation;
use crate::transforms::preprocess::Image;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Robot {
    Libero,
    Aloha,
    Native,
}

impl FromStr for Robot {
    type Err = String;
    fn from_str(s: &str) -> Result<Robot, String> {
        match s {
            "libero" => Ok(Robot::Libero),
            "aloha" => Ok(Robot::Aloha),
            "native" => Ok(Robot::Native),
            other => Err(format!("unknown robot {other:?}: libero, aloha or native")),
        }
    }
}

impl Robot {
    pub fn name(self) -> &'static str {
        match self {
            Robot::Libero => "libero",
            Robot::Aloha => "aloha",
            Robot::Native => "native",
        }
    }

    /// Which layout a dict is in, from its keys.
    pub fn detect(obs: &BTreeMap<String, Item>) -> Result<Robot, String> {
        if obs.contains_key("observation/image") || obs.contains_key("observation/state") {
            return Ok(Robot::Libero);
        }
        match obs.get("images") {
            Some(Item::Map(m)) if m.keys().any(|k| k.starts_with("cam_")) => Ok(Robot::Aloha),
            Some(Item::Map(_)) => Ok(Robot::Native),
            _ => Err(format!(
                "observation keys {:?} match no robot layout: libero (`observation/image`, `observation/state`, `prompt`), aloha or native (`images`, `state`, `prompt`)",
                obs.keys().collect::<Vec<_>>()
            )),
        }
    }

    /// The observation dict for the model, whose cameras are `cameras`.
    pub fn to_observation(
        self,
        obs: &BTreeMap<String, Item>,
        cameras: &[String],
    ) -> Result<Observation, String> {
        let (images, state_key) = match self {
            Robot::Libero => {
                let mut images = BTreeMap::new();
                for (slot, key) in ["observation/image", "observation/wrist_image"]
                    .iter()
                    .enumerate()
                {
                    if let (Some(item), Some(cam)) = (obs.get(*key), cameras.get(slot)) {
                        images.insert(cam.clone(), image(item, key, Layout::Hwc)?);
                    }
                }
                if !obs.contains_key("observation/image") {
                    return Err("missing key `observation/image`".into());
                }
                (images, "observation/state")
            }
            Robot::Aloha => {
                let m = images_map(obs)?;
                let mut images = BTreeMap::new();
                for key in m.keys() {
                    if !["cam_high", "cam_left_wrist", "cam_right_wrist", "cam_low"]
                        .contains(&key.as_str())
                    {
                        return Err(format!("unknown ALOHA camera `images.{key}`"));
                    }
                }
                // A model trained on lerobot's ALOHA data names its cameras `cam_*`: match
                // them by name. One with openpi's names takes openpi's order (cam_high as the
                // base camera, then the left and the right wrist; cam_low is not used).
                let by_name = cameras.iter().any(|c| m.contains_key(c.as_str()));
                if by_name {
                    // openpi's ALOHA clients send all four cameras; a model trained on three
                    // leaves the other out, as openpi's own transform leaves cam_low.
                    for (key, item) in m.iter().filter(|(k, _)| cameras.contains(k)) {
                        let img = image(item, &format!("images.{key}"), Layout::Chw)?;
                        images.insert(key.clone(), img);
                    }
                } else {
                    for (slot, key) in ["cam_high", "cam_left_wrist", "cam_right_wrist"]
                        .iter()
                        .enumerate()
                    {
                        if let (Some(item), Some(cam)) = (m.get(*key), cameras.get(slot)) {
                            images.insert(
                                cam.clone(),
                                image(item, &format!("images.{key}"), Layout::Chw)?,
                            );
                        }
                    }
                }
                (images, "state")
            }
            Robot::Native => {
                let m = images_map(obs)?;
                let mut images = BTreeMap::new();
                for (key, item) in m {
                    if !cameras.contains(key) {
                        return Err(format!(
                            "camera `images.{key}` is not one of the model's {cameras:?}"
                        ));
                    }
                    images.insert(
                        key.clone(),
                        image(item, &format!("images.{key}"), Layout::Hwc)?,
                    );
                }
                (images, "state")
            }
        };
        if images.is_empty() {
            return Err("the observation has no camera image".into());
        }
        let state = match obs.get(state_key) {
            Some(Item::Array(a)) if a.shape.len() == 1 => a.to_f32(),
            Some(Item::Array(a)) => {
                return Err(format!(
                    "`{state_key}` must be 1-D, not of shape {:?}",
                    a.shape
                ))
            }
            Some(Item::List(l)) => l
                .iter()
                .map(|x| match x {
                    Item::Float(f) => Ok(*f as f32),
                    Item::Int(i) => Ok(*i as f32),
                    _ => Err(format!("`{state_key}` must hold numbers")),
                })
                .collect::<Result<_, _>>()?,
            Some(other) => {
                return Err(format!(
                    "`{state_key}` must be an ndarray, not {}",
                    other.kind()
                ))
            }
            None => return Err(format!("missing key `{state_key}`")),
        };
        if state.iter().any(|v| !v.is_finite()) {
            return Err(format!("`{state_key}` has NaN or infinite values"));
        }
        let prompt = match obs.get("prompt") {
            Some(Item::Str(s)) => s.clone(),
            Some(Item::Bytes(b)) => {
                String::from_utf8(b.clone()).map_err(|_| "`prompt` is not UTF-8".to_string())?
            }
            Some(other) => return Err(format!("`prompt` must be a string, not {}", other.kind())),
            None => return Err("missing key `prompt`".into()),
        };
        if prompt.trim().is_empty() {
            return Err(
                "`prompt` is empty: π0 needs the task or command to act on, e.g. \"pick up the red cup\""
                    .into(),
            );
        }
        Ok(Observation {
            images,
            state,
            prompt,
        })
    }
}

fn images_map(obs: &BTreeMap<String, Item>) -> Result<&BTreeMap<String, Item>, String> {
    match obs.get("images") {
        Some(Item::Map(m)) => Ok(m),
        Some(other) => Err(format!(
            "`images` must be a map of camera name to image, not {}",
            other.kind()
        )),
        None => Err("missing key `images`".into()),
    }
}

#[derive(Clone, Copy)]
enum Layout {
    Hwc,
    Chw,
}

/// The largest image side taken: past it a frame is not a camera image (and the resize to the
/// model's size would cost more than the inference).
pub const MAX_SIDE: usize = 4096;
/// The smallest image side taken: a frame smaller than 16 px carries less than one SigLIP
/// patch (8 to 14 px in every model here) of picture once scaled to the model's size, so it is
/// a mistaken shape (a 1x1 or 2x2 array), not a camera.
pub const MIN_SIDE: usize = 16;

/// The model cameras `obs` has no image for, which the policy masks: a reply reports them, as
/// a robot losing a camera otherwise goes on being served without a word.
pub fn missing_cameras<'a>(obs: &Observation, cameras: &'a [String]) -> Vec<&'a str> {
    cameras
        .iter()
        .filter(|c| !obs.images.contains_key(c.as_str()))
        .map(String::as_str)
        .collect()
}

fn image(item: &Item, key: &str, layout: Layout) -> Result<Image, String> {
    let Item::Array(a) = item else {
        return Err(format!(
            "`{key}` must be an image ndarray, not {}",
            item.kind()
        ));
    };
    let (h, w, c) = match (layout, a.shape.as_slice()) {
        (Layout::Hwc, &[h, w, c]) => (h, w, c),
        (Layout::Chw, &[c, h, w]) => (h, w, c),
        _ => {
            let want = match layout {
                Layout::Hwc => "HxWx3",
                Layout::Chw => "3xHxW",
            };
            return Err(format!(
                "`{key}` must be {want}, not of shape {:?}",
                a.shape
            ));
        }
    };
    if c != 3 {
        return Err(format!(
            "`{key}` of shape {:?} is not a 3-channel image",
            a.shape
        ));
    }
    if h < MIN_SIDE || w < MIN_SIDE || h > MAX_SIDE || w > MAX_SIDE {
        return Err(format!(
            "`{key}` is {h}x{w} px; images are {MIN_SIDE} to {MAX_SIDE} px a side"
        ));
    }
    let values: Vec<u8> = match a.dtype {
        Dtype::U8 => a.data.clone(),
        Dtype::F32 | Dtype::F64 | Dtype::F16 => {
            let f = a.to_f32();
            if let Some(v) = f.iter().find(|v| !v.is_finite()) {
                return Err(format!(
                    "`{key}` has a {v} pixel; float images must be finite"
                ));
            }
            let (lo, hi) = f
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                });
            if lo < 0.0 || hi > 1.0 {
                let hint = if hi > 1.0 {
                    "; send 0-255 pixels as uint8"
                } else {
                    ""
                };
                return Err(format!(
                    "`{key}` is a float image with values in [{lo}, {hi}]; float images must be in [0, 1]{hint}"
                ));
            }
            f.into_iter().map(|v| (v * 255.0).round() as u8).collect()
        }
        other => {
            return Err(format!(
                "`{key}` has dtype {}; images are uint8 (or float in [0, 1])",
                other.as_str()
            ))
        }
    };
    let data = match layout {
        Layout::Hwc => values,
        Layout::Chw => {
            let mut hwc = vec![0u8; h * w * 3];
            for ch in 0..3 {
                for i in 0..h * w {
                    hwc[i * 3 + ch] = values[ch * h * w + i];
                }
            }
            hwc
        }
    };
    Ok(Image::U8 {
        height: h,
        width: w,
        data,
    })
}

fn hwc_array(cam: &str, img: &Image) -> Result<NdArray, String> {
    let Image::U8 {
        height,
        width,
        data,
    } = img
    else {
        return Err(format!("camera {cam}: the wire carries uint8 images"));
    };
    NdArray::from_u8(vec![*height, *width, 3], data.clone())
        .map_err(|e| format!("camera {cam}: {e}"))
}

fn chw_array(cam: &str, img: &Image) -> Result<NdArray, String> {
    let hwc = hwc_array(cam, img)?;
    let (h, w) = (hwc.shape[0], hwc.shape[1]);
    let mut chw = vec![0u8; h * w * 3];
    for i in 0..h * w {
        for ch in 0..3 {
            chw[ch * h * w + i] = hwc.data[i * 3 + ch];
        }
    }
    NdArray::from_u8(vec![3, h, w], chw).map_err(|e| format!("camera {cam}: {e}"))
}

/// Removes the optional `noise` entry from an observation dict and checks it: `horizon` x
/// `dim` floats (a leading batch dimension of 1 is allowed), every value finite.
pub fn take_noise(
    obs: &mut BTreeMap<String, Item>,
    horizon: usize,
    dim: usize,
) -> Result<Option<Vec<f32>>, String> {
    let Some(item) = obs.remove("noise") else {
        return Ok(None);
    };
    let Item::Array(a) = item else {
        return Err(format!(
            "`noise` must be a float ndarray of shape [{horizon}, {dim}], not {}",
            item.kind()
        ));
    };
    if !matches!(a.dtype, Dtype::F16 | Dtype::F32 | Dtype::F64) {
        return Err(format!(
            "`noise` has dtype {}; send float16, float32 or float64",
            a.dtype.as_str()
        ));
    }
    let shape_ok = match a.shape.as_slice() {
        [h, d] => (*h, *d) == (horizon, dim),
        [1, h, d] => (*h, *d) == (horizon, dim),
        _ => false,
    };
    if !shape_ok {
        return Err(format!(
            "`noise` has shape {:?}; this policy takes [{horizon}, {dim}] (action_horizon x max_action_dim)",
            a.shape
        ));
    }
    let values = a.to_f32();
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(format!("`noise` value {i} is {} (not finite)", values[i]));
    }
    Ok(Some(values))
}

/// Adds `noise` (`horizon` x `dim`, row-major) to a dict made by [`robot_dict`].
pub fn with_noise(dict: Item, noise: &[f32], horizon: usize, dim: usize) -> Result<Item, String> {
    let Item::Map(mut m) = dict else {
        return Err("an observation dict is a map".into());
    };
    let a = NdArray::from_f32(vec![horizon, dim], noise).map_err(|e| format!("`noise`: {e}"))?;
    m.insert("noise".into(), Item::Array(a));
    Ok(Item::Map(m))
}

/// The observation as `robot`'s dict, the inverse of [`Robot::to_observation`]: what a client
/// sends. `cameras` orders the images into the robot's slots (libero: image, wrist image;
/// aloha: high, left wrist, right wrist); native keeps the names.
pub fn robot_dict(robot: Robot, obs: &Observation, cameras: &[String]) -> Result<Item, String> {
    let state = Item::Array(
        NdArray::from_f32(vec![obs.state.len()], &obs.state).map_err(|e| e.to_string())?,
    );
    let prompt = Item::Str(obs.prompt.clone());
    let slot = |i: usize| {
        cameras
            .get(i)
            .and_then(|c| obs.images.get(c).map(|img| (c, img)))
    };
    Ok(match robot {
        Robot::Native => {
            let mut images = BTreeMap::new();
            for (cam, img) in &obs.images {
                images.insert(cam.clone(), Item::Array(hwc_array(cam, img)?));
            }
            Item::map([
                ("images", Item::Map(images)),
                ("state", state),
                ("prompt", prompt),
            ])
        }
        Robot::Libero => {
            let mut m = BTreeMap::new();
            for (i, key) in ["observation/image", "observation/wrist_image"]
                .iter()
                .enumerate()
            {
                if let Some((cam, img)) = slot(i) {
                    m.insert(key.to_string(), Item::Array(hwc_array(cam, img)?));
                }
            }
            m.insert("observation/state".into(), state);
            m.insert("prompt".into(), prompt);
            Item::Map(m)
        }
        Robot::Aloha => {
            let mut images = BTreeMap::new();
            for (i, key) in ["cam_high", "cam_left_wrist", "cam_right_wrist"]
                .iter()
                .enumerate()
            {
                if let Some((cam, img)) = slot(i) {
                    images.insert(key.to_string(), Item::Array(chw_array(cam, img)?));
                }
            }
            Item::map([
                ("images", Item::Map(images)),
                ("state", state),
                ("prompt", prompt),
            ])
        }
    })
}

/// The native dict of an observation.
pub fn native_dict(obs: &Observation) -> Result<Item, String> {
    robot_dict(Robot::Native, obs, &[])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cams() -> Vec<String> {
        vec![
            "base_0_rgb".into(),
            "left_wrist_0_rgb".into(),
            "right_wrist_0_rgb".into(),
        ]
    }

    fn dict(entries: Vec<(&'static str, Item)>) -> BTreeMap<String, Item> {
        entries
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    #[test]
    fn libero_maps_image_and_wrist_to_the_first_two_cameras() {
        let img = Item::Array(NdArray::from_u8(vec![16, 16, 3], vec![7; 16 * 16 * 3]).unwrap());
        let obs = dict(vec![
            ("observation/image", img.clone()),
            ("observation/wrist_image", img),
            (
                "observation/state",
                Item::Array(NdArray::from_f32(vec![2], &[1.0, 2.0]).unwrap()),
            ),
            ("prompt", Item::Str("pick".into())),
        ]);
        assert_eq!(Robot::detect(&obs).unwrap(), Robot::Libero);
        let o = Robot::Libero.to_observation(&obs, &cams()).unwrap();
        assert_eq!(
            o.images.keys().collect::<Vec<_>>(),
            ["base_0_rgb", "left_wrist_0_rgb"]
        );
        assert_eq!(o.state, [1.0, 2.0]);
    }

    #[test]
    fn aloha_images_are_chw_and_become_hwc() {
        // Channel c of pixel i holds 10c + i % 10.
        let chw: Vec<u8> = (0..3)
            .flat_map(|c| (0..256).map(move |i| (10 * c + i % 10) as u8))
            .collect();
        let images = Item::map([(
            "cam_high",
            Item::Array(NdArray::from_u8(vec![3, 16, 16], chw).unwrap()),
        )]);
        let obs = dict(vec![
            ("images", images),
            (
                "state",
                Item::Array(NdArray::from_f32(vec![1], &[0.0]).unwrap()),
            ),
            ("prompt", Item::Str("fold".into())),
        ]);
        assert_eq!(Robot::detect(&obs).unwrap(), Robot::Aloha);
        let o = Robot::Aloha.to_observation(&obs, &cams()).unwrap();
        let Image::U8 { data, .. } = &o.images["base_0_rgb"] else {
            panic!()
        };
        assert_eq!(&data[..6], &[0, 10, 20, 1, 11, 21]);

        // A model whose cameras carry ALOHA's own names takes them by name, in any order.
        let named: Vec<String> = ["cam_left_wrist", "cam_high"].map(String::from).to_vec();
        let Item::Map(mut m) = obs["images"].clone() else {
            panic!()
        };
        m.insert("cam_low".into(), m["cam_high"].clone());
        let mut four = obs.clone();
        four.insert("images".into(), Item::Map(m));
        let o = Robot::Aloha.to_observation(&four, &named).unwrap();
        assert_eq!(o.images.keys().collect::<Vec<_>>(), ["cam_high"]);
    }

    #[test]
    fn bad_observations_say_what_is_wrong() {
        let img = |shape: Vec<usize>| {
            Item::Array(
                NdArray::new(Dtype::U8, shape.clone(), vec![0; shape.iter().product()]).unwrap(),
            )
        };
        let state = Item::Array(NdArray::from_f32(vec![1], &[0.0]).unwrap());
        let cases: Vec<(BTreeMap<String, Item>, &str)> = vec![
            (
                dict(vec![
                    ("observation/state", state.clone()),
                    ("prompt", Item::Str("x".into())),
                ]),
                "observation/image",
            ),
            (
                dict(vec![
                    ("observation/image", img(vec![2, 2, 4])),
                    ("observation/state", state.clone()),
                    ("prompt", Item::Str("x".into())),
                ]),
                "3-channel",
            ),
            (
                dict(vec![
                    ("observation/image", img(vec![2, 2])),
                    ("observation/state", state.clone()),
                    ("prompt", Item::Str("x".into())),
                ]),
                "HxWx3",
            ),
            (
                dict(vec![
                    ("observation/image", img(vec![16, 16, 3])),
                    ("prompt", Item::Str("x".into())),
                ]),
                "observation/state",
            ),
            (
                dict(vec![
                    ("observation/image", img(vec![16, 16, 3])),
                    ("observation/state", state.clone()),
                ]),
                "prompt",
            ),
            (
                dict(vec![
                    ("observation/image", img(vec![16, 16, 3])),
                    ("observation/state", state.clone()),
                    ("prompt", Item::Int(3)),
                ]),
                "prompt",
            ),
            (
                dict(vec![
                    ("observation/image", Item::Str("x".into())),
                    ("observation/state", state.clone()),
                    ("prompt", Item::Str("x".into())),
                ]),
                "image ndarray",
            ),
        ];
        let float_img =
            |values: Vec<f32>| Item::Array(NdArray::from_f32(vec![16, 16, 3], &values).unwrap());
        let mut nan = vec![0.5; 16 * 16 * 3];
        nan[100] = f32::NAN;
        let cases_more: Vec<(BTreeMap<String, Item>, &str)> = vec![
            (img(vec![1, 1, 3]), "`observation/image` is 1x1 px; images are 16 to 4096"),
            (img(vec![16, 8, 3]), "16x8 px"),
            (
                float_img(vec![200.0; 16 * 16 * 3]),
                "`observation/image` is a float image with values in [200, 200]; float images must be in [0, 1]; send 0-255 pixels as uint8",
            ),
            (float_img(vec![-0.5; 16 * 16 * 3]), "must be in [0, 1]"),
            (float_img(nan), "`observation/image` has a NaN pixel"),
        ]
        .into_iter()
        .map(|(image, why)| {
            (
                dict(vec![
                    ("observation/image", image),
                    ("observation/state", state.clone()),
                    ("prompt", Item::Str("x".into())),
                ]),
                why,
            )
        })
        .chain([
            (
                dict(vec![
                    ("observation/image", img(vec![16, 16, 3])),
                    ("observation/state", state.clone()),
                    ("prompt", Item::Str(" ".into())),
                ]),
                "`prompt` is empty",
            ),
            (
                dict(vec![
                    ("observation/image", img(vec![16, 16, 3])),
                    (
                        "observation/state",
                        Item::Array(NdArray::from_f32(vec![2], &[0.0, f32::NAN]).unwrap()),
                    ),
                    ("prompt", Item::Str("x".into())),
                ]),
                "`observation/state` has NaN",
            ),
        ])
        .collect();
        for (obs, why) in cases.into_iter().chain(cases_more) {
            let e = Robot::Libero.to_observation(&obs, &cams()).unwrap_err();
            assert!(e.contains(why), "{e:?} should mention {why}");
        }
        let native = dict(vec![
            ("images", Item::map([("head", img(vec![16, 16, 3]))])),
            ("state", state),
            ("prompt", Item::Str("x".into())),
        ]);
        assert!(Robot::Native
            .to_observation(&native, &cams())
            .unwrap_err()
            .contains("not one of the model's"));
        assert!(Robot::detect(&dict(vec![("foo", Item::Nil)])).is_err());
    }

    #[test]
    fn float_images_in_0_1_become_uint8_and_missing_cameras_are_named() {
        let obs = dict(vec![
            (
                "observation/image",
                Item::Array(NdArray::from_f32(vec![16, 16, 3], &[1.0; 16 * 16 * 3]).unwrap()),
            ),
            (
                "observation/state",
                Item::Array(NdArray::from_f32(vec![1], &[0.0]).unwrap()),
            ),
            ("prompt", Item::Str("pick".into())),
        ]);
        let o = Robot::Libero.to_observation(&obs, &cams()).unwrap();
        let Image::U8 { data, .. } = &o.images["base_0_rgb"] else {
            panic!()
        };
        assert!(data.iter().all(|&v| v == 255));
        assert_eq!(
            missing_cameras(&o, &cams()),
            ["left_wrist_0_rgb", "right_wrist_0_rgb"]
        );
    }

    #[test]
    fn robot_dicts_invert_the_transforms() {
        let img = |v: u8| Image::U8 {
            height: 16,
            width: 24,
            data: (0..16 * 24 * 3).map(|i| i as u8 ^ v).collect(),
        };
        let obs = Observation {
            images: [
                ("base_0_rgb".to_string(), img(0)),
                ("left_wrist_0_rgb".to_string(), img(9)),
            ]
            .into(),
            state: vec![1.0, -2.0],
            prompt: "pick up the red cup".into(),
        };
        for robot in [Robot::Native, Robot::Libero, Robot::Aloha] {
            let Item::Map(d) = robot_dict(robot, &obs, &cams()).unwrap() else {
                panic!()
            };
            assert_eq!(Robot::detect(&d).unwrap(), robot);
            assert_eq!(robot.to_observation(&d, &cams()).unwrap(), obs, "{robot:?}");
        }
    }
}
