//! Measuring tools behind `pi0` subcommands: the policy benchmark, the check against lerobot's
//! golden tensors, and open-loop action error on a dataset.

pub mod bench;
pub mod open_loop;
pub mod reference;
