//! The bounded pool that computes certificates off the async runtime (SPEC §2.5).
//!
//! CONTRACT (skeleton): the certificate-jobs owner completes this; `new` must stay cheap and
//! infallible because the server builds it at start-up.

pub struct JobQueue {
    pub workers: usize,
    pub capacity: usize,
}

impl JobQueue {
    pub fn new(workers: usize, capacity: usize) -> Self {
        JobQueue { workers, capacity }
    }
}
