//! Serving the policy over openpi's websocket protocol, and being a client of it: the
//! msgpack-numpy wire format, the per-robot observation transforms, the server and the client.

pub mod client;
pub mod listen;
pub mod numpy;
pub mod server;
pub mod transforms;

pub use client::{RemoteError, RemotePolicy, Timing};
pub use server::{keys_match, metadata, router, serve, ServeConfig};
pub use transforms::Robot;
