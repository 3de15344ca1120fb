//! High-level policies that turn a task and the robot's view into the next low-level command.
//! It builds on `low_level`'s blocks; the command sources arrive with the orchestrator.
