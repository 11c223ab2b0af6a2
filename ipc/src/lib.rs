//! gousm-ipc: iceoryx2 services for stereo frames and disparity (zero-copy shared memory).
