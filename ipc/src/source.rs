//! Camera sources (in progress).
