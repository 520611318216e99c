//! Replay (below).
