//! Prioritized replay buffer and its iceoryx2/gRPC service (filled by the replay issue).
