//! gousm-runtime: the on-vehicle pipeline (receive -> preprocess -> forward -> occlusion + GOAPP
//! -> publish), joined by bounded lock-free queues with preallocated, recycled buffers.
