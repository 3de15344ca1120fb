//! `RemotePolicy`: a client of an openpi-protocol policy server (this project's or openpi's own),
//! with the same `infer(observation) -> action chunk` as the local [`Policy`](crate::Policy). It
//! sends the native observation dict (camera names as the model's), so the server's camera
//! mapping is the identity.

use std::net::TcpStream;
use std::time::Instant;

use tungstenite::client::IntoClientRequest;
use tungstenite::{Message, WebSocket};

use super::numpy::{self, Item};
use super::transforms::{robot_dict, with_noise, Robot};
use crate::policy::{ActionChunk, ChunkPolicy, Observation};

#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("connecting to {url}: {message}")]
    Connect { url: String, message: String },
    #[error("the policy server at {url} said: {message}")]
    Server { url: String, message: String },
    #[error("talking to the policy server at {url}: {message}")]
    Protocol { url: String, message: String },
}

/// Timings of the last round trip.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timing {
    /// Send to receive, as the client saw it.
    pub round_trip_ms: f64,
    /// The server's own `server_timing.infer_ms` (decode, transform, infer, encode).
    pub server_infer_ms: f64,
    /// `server_timing.queue_ms`: waiting for a free inference slot (this project's servers).
    pub server_queue_ms: f64,
    /// The model's time, `policy_timing.infer_ms`.
    pub policy_infer_ms: f64,
}

pub struct RemotePolicy {
    url: String,
    ws: WebSocket<TcpStream>,
    metadata: Item,
    /// The dict layout sent, and the camera order of its slots.
    robot: Robot,
    cameras: Vec<String>,
    pub last: Timing,
}

impl RemotePolicy {
    /// Connects to `ws://host:port` and reads the metadata frame; observations go out as the
    /// native dict (camera names as the model's).
    pub fn connect(url: &str, api_key: Option<&str>) -> Result<RemotePolicy, RemoteError> {
        Self::connect_as(url, api_key, Robot::Native, Vec::new())
    }

    /// As [`connect`](Self::connect), sending observations in `robot`'s layout (for a server
    /// that expects LIBERO or ALOHA dicts, such as openpi's own), with `cameras` giving which
    /// camera fills which slot.
    pub fn connect_as(
        url: &str,
        api_key: Option<&str>,
        robot: Robot,
        cameras: Vec<String>,
    ) -> Result<RemotePolicy, RemoteError> {
        let connect_err = |message: String| RemoteError::Connect {
            url: url.to_string(),
            message,
        };
        let mut req = url
            .into_client_request()
            .map_err(|e| connect_err(e.to_string()))?;
        if let Some(key) = api_key {
            req.headers_mut().insert(
                "Authorization",
                format!("Api-Key {key}")
                    .parse()
                    .map_err(|_| connect_err("the API key is not a valid header value".into()))?,
            );
        }
        let host = req.uri().host().unwrap_or("127.0.0.1").to_string();
        let port = req.uri().port_u16().unwrap_or(8000);
        let stream =
            TcpStream::connect((host.as_str(), port)).map_err(|e| connect_err(e.to_string()))?;
        stream.set_nodelay(true).ok();
        let (mut ws, _) =
            tungstenite::client(req, stream).map_err(|e| connect_err(e.to_string()))?;
        let metadata = match ws.read() {
            Ok(Message::Binary(b)) => {
                numpy::decode(&b).map_err(|e| connect_err(format!("metadata: {e}")))?
            }
            Ok(other) => {
                return Err(connect_err(format!(
                    "expected the metadata frame, got {other:?}"
                )))
            }
            Err(e) => return Err(connect_err(e.to_string())),
        };
        Ok(RemotePolicy {
            url: url.to_string(),
            ws,
            metadata,
            robot,
            cameras,
            last: Timing::default(),
        })
    }

    pub fn metadata(&self) -> &Item {
        &self.metadata
    }

    /// An integer field of the metadata (`action_dim`, `image_size`, ...).
    pub fn metadata_int(&self, key: &str) -> Option<i64> {
        match &self.metadata {
            Item::Map(m) => match m.get(key) {
                Some(Item::Int(i)) => Some(*i),
                _ => None,
            },
            _ => None,
        }
    }

    pub fn infer(&mut self, obs: &Observation) -> Result<ActionChunk, RemoteError> {
        self.infer_with_noise(obs, None)
    }

    /// As [`RemotePolicy::infer`], from a fixed `noise` (the server's `noise_shape`, row-major)
    /// when one is given: the same noise gives the same chunk.
    pub fn infer_with_noise(
        &mut self,
        obs: &Observation,
        noise: Option<&[f32]>,
    ) -> Result<ActionChunk, RemoteError> {
        let protocol = |message: String| RemoteError::Protocol {
            url: self.url.clone(),
            message,
        };
        let mut dict = robot_dict(self.robot, obs, &self.cameras).map_err(protocol)?;
        if let Some(noise) = noise {
            let (h, d) = self.noise_shape().ok_or_else(|| {
                protocol(
                    "the server's metadata has no `noise_shape`: it takes no fixed noise".into(),
                )
            })?;
            dict = with_noise(dict, noise, h, d).map_err(protocol)?;
        }
        self.infer_dict(&dict)
    }

    /// `[action_horizon, max_action_dim]`, the shape of the noise the server takes.
    pub fn noise_shape(&self) -> Option<(usize, usize)> {
        let Item::Map(m) = &self.metadata else {
            return None;
        };
        match m.get("noise_shape") {
            Some(Item::List(l)) => match l.as_slice() {
                [Item::Int(h), Item::Int(d)] => {
                    Some((usize::try_from(*h).ok()?, usize::try_from(*d).ok()?))
                }
                _ => None,
            },
            _ => None,
        }
    }

    /// Sends any observation dict (another robot's layout) and returns the chunk.
    pub fn infer_dict(&mut self, dict: &Item) -> Result<ActionChunk, RemoteError> {
        let url = self.url.clone();
        let protocol = |message: String| RemoteError::Protocol {
            url: url.clone(),
            message,
        };
        let t0 = Instant::now();
        self.ws
            .send(Message::binary(numpy::encode(dict)))
            .map_err(|e| protocol(e.to_string()))?;
        let reply = loop {
            match self.ws.read().map_err(|e| protocol(e.to_string()))? {
                Message::Binary(b) => break b,
                Message::Text(t) => {
                    return Err(RemoteError::Server {
                        url: url.clone(),
                        message: t.to_string(),
                    })
                }
                Message::Close(f) => return Err(protocol(format!("closed: {f:?}"))),
                _ => continue,
            }
        };
        let round_trip_ms = t0.elapsed().as_secs_f64() * 1e3;
        let Item::Map(m) = numpy::decode(&reply).map_err(|e| protocol(e.to_string()))? else {
            return Err(protocol("the reply is not a dict".into()));
        };
        let Some(Item::Array(a)) = m.get("actions") else {
            return Err(protocol("the reply has no `actions` ndarray".into()));
        };
        let &[h, d] = a.shape.as_slice() else {
            return Err(protocol(format!(
                "`actions` has shape {:?}, not [H, D]",
                a.shape
            )));
        };
        let timing = |outer: &str, inner: &str| match m.get(outer) {
            Some(Item::Map(t)) => match t.get(inner) {
                Some(Item::Float(f)) => *f,
                Some(Item::Int(i)) => *i as f64,
                _ => f64::NAN,
            },
            _ => f64::NAN,
        };
        self.last = Timing {
            round_trip_ms,
            server_infer_ms: timing("server_timing", "infer_ms"),
            server_queue_ms: timing("server_timing", "queue_ms"),
            policy_infer_ms: timing("policy_timing", "infer_ms"),
        };
        let values = a.to_f32();
        Ok(ActionChunk {
            actions: (0..h)
                .map(|i| values[i * d..(i + 1) * d].to_vec())
                .collect(),
        })
    }
}

impl ChunkPolicy for RemotePolicy {
    fn infer_chunk(&mut self, obs: &Observation) -> crate::Result<ActionChunk> {
        self.infer(obs)
            .map_err(|e| crate::Error::Input(e.to_string()))
    }
    fn image_size(&self) -> Option<usize> {
        self.metadata_int("image_size")
            .and_then(|s| usize::try_from(s).ok())
    }
    fn cameras(&self) -> Option<Vec<String>> {
        match &self.metadata {
            Item::Map(m) => match m.get("cameras") {
                Some(Item::List(names)) => names
                    .iter()
                    .map(|n| match n {
                        Item::Str(s) => Some(s.clone()),
                        _ => None,
                    })
                    .collect(),
                _ => None,
            },
            _ => None,
        }
    }
}
