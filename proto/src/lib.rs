//! Protocol buffers and gRPC services shared by replay, learner and actors (filled by the replay issue).
