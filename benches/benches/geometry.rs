//! Occlusion mask and GOAPP at 1242x375, one thread (in progress).
fn main() {}
