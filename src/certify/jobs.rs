//! The bounded pool that computes certificates off the async runtime (SPEC §2.5).
//!
//! A fixed number of plain `std` threads take jobs from one FIFO queue. Invariants:
//! - at most `capacity` jobs are *in flight* (queued or running); `submit` refuses past that, so
//!   memory and CPU stay bounded whatever clients send;
//! - a job moves `queued → running → done | failed`, never back; progress only grows;
//! - at most `keep_finished` finished jobs are kept (the oldest finished one is dropped first);
//! - `delete` of a queued job frees its slot at once; a running job is forgotten at once (later
//!   `get`s say unknown) and asked to stop: the engine checks inside its loops and stops within
//!   a fraction of a second (one factorisation and one batched product at most). Until then it
//!   still counts as in flight: it still holds a core;
//! - every job runs held to the pool's [`Limits`] (solves, work, memory); the API checks the
//!   estimate before it submits, the engine enforces the solves while it runs;
//! - every job has an owner (a tenant's name, `""` without tenancy): the `*_as` methods see only
//!   the owner's jobs, so another owner's id is as unknown as one never submitted;
//! - [`JobQueue::shutdown`] (and dropping the pool) drops the queued jobs and stops the running
//!   ones the same way, so a server stops within about a second whatever it was computing.
//!
//! - with [`JobQueue::persist_in`] (a data directory), a job's input is on disk before `submit`
//!   returns, and its outcome before it shows as finished; at start-up finished jobs come back
//!   as they were and unfinished ones (queued, running, or stopped by a shutdown) are queued
//!   again, or failed with the reason when their input cannot be read.
//!
//! `new` only allocates: threads start on the first `submit`, so building the pool at start-up
//! cannot fail. Dropping the pool stops the workers after their current job. Nothing here knows
//! about HTTP; metrics arrive through the [`JobObserver`] hook.

use std::collections::{HashMap, VecDeque};
use std::io;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use tokio::sync::oneshot;

use super::report::ReportOptions;
use super::{Certificate, CertifyError, Limits, PathInput, Progress};

/// Finished jobs kept when nobody says otherwise (the config's default `keep_finished`).
pub const DEFAULT_KEEP_FINISHED: usize = 256;

/// The work of one job: compute a certificate, reporting progress.
pub type Task = Box<dyn FnOnce(&dyn Progress) -> super::Result<Certificate> + Send + 'static>;

/// Where a job is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Done,
    Failed,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Done => "done",
            JobStatus::Failed => "failed",
        }
    }

    pub fn is_finished(self) -> bool {
        matches!(self, JobStatus::Done | JobStatus::Failed)
    }
}

/// How a job left the pool, for the `certificates_total{status}` counter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JobOutcome {
    Done,
    Failed,
    /// Deleted while queued or running; its result (if any) was discarded.
    Cancelled,
    /// Refused at submission because the pool was full.
    Refused,
}

impl JobOutcome {
    pub fn as_str(self) -> &'static str {
        match self {
            JobOutcome::Done => "done",
            JobOutcome::Failed => "failed",
            JobOutcome::Cancelled => "cancelled",
            JobOutcome::Refused => "refused",
        }
    }
}

/// Why a job failed, kept as data (the engine's error is not `Clone`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobFailure {
    /// `invalid_input`, `unsupported`, `over_limit`, `numerical`, `cancelled` or `internal`
    /// (the engine panicked).
    pub code: &'static str,
    pub message: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

impl From<CertifyError> for JobFailure {
    fn from(error: CertifyError) -> Self {
        let message = error.to_string();
        match error {
            CertifyError::InvalidInput { field, .. } => JobFailure {
                code: "invalid_input",
                message,
                field: Some(field),
            },
            CertifyError::Unsupported { .. } => JobFailure {
                code: "unsupported",
                message,
                field: None,
            },
            CertifyError::Numerical { .. } => JobFailure {
                code: "numerical",
                message,
                field: None,
            },
            CertifyError::OverLimit { field, .. } => JobFailure {
                code: "over_limit",
                message,
                field: Some(field),
            },
            CertifyError::Cancelled => JobFailure {
                code: "cancelled",
                message,
                field: None,
            },
        }
    }
}

/// A consistent copy of one job's state. The certificate is shared, not copied.
#[derive(Clone, Debug)]
pub struct JobSnapshot {
    pub id: String,
    pub status: JobStatus,
    /// In [0, 1]; exactly 1 once done.
    pub progress: f64,
    /// Unix time in milliseconds.
    pub submitted_ms: u64,
    pub started_ms: Option<u64>,
    pub finished_ms: Option<u64>,
    pub error: Option<JobFailure>,
    pub result: Option<Arc<Certificate>>,
    /// What the report needs beyond the certificate (taken from the input at submission).
    pub report: ReportOptions,
}

/// Refusals of [`JobQueue::submit`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum JobError {
    #[error(
        "the certificate pool is full: {in_flight} of {capacity} jobs are queued or running; \
         retry when one has finished"
    )]
    QueueFull { capacity: usize, in_flight: usize },
    #[error("the server is shutting down and takes no new certificate jobs")]
    ShuttingDown,
    #[error("could not start a certificate worker thread: {message}")]
    WorkerSpawn { message: String },
    /// The input could not be written to the data directory, so the job was not queued.
    #[error("could not keep the job in the data directory: {message}")]
    Storage { message: String },
}

/// Hooks for metrics: called with the pool's lock released, from any thread.
pub trait JobObserver: Send + Sync {
    /// Jobs queued or running after a change.
    fn in_flight(&self, jobs: usize);
    /// A job left the pool; `seconds` is its compute time when it ran to the end.
    fn outcome(&self, outcome: JobOutcome, seconds: Option<f64>);
}

/// The pool. Cheap to build; share it behind an `Arc`.
pub struct JobQueue {
    /// Worker threads (at least 1).
    pub workers: usize,
    /// Jobs queued or running at most (at least 1).
    pub capacity: usize,
    /// What every job is held to.
    limits: Limits,
    shared: Arc<Shared>,
}

struct Shared {
    state: Mutex<State>,
    /// Signalled when a job is queued or the pool shuts down.
    work: Condvar,
    keep_finished: AtomicUsize,
    observer: OnceLock<Arc<dyn JobObserver>>,
    /// Where jobs are kept across restarts, when the server has a data directory.
    persist: OnceLock<Persist>,
}

/// The files of persisted jobs: the input from submission until the outcome is written, then
/// `{id}.done.cbor` (CBOR: a certificate may hold non-finite values). Each is written to a
/// temporary name, synced and renamed, so a file is whole or absent.
///
/// The input is `{id}.input.bin`: [`INPUT_MAGIC`], the u64 little-endian length of a small JSON
/// of the owner and the submission time, that JSON, then the path as the binary container of
/// [`super::binary`]. A dense path of S = 1000, A = 4 and 11 knots is then 352 MB copied instead
/// of 969 MB of JSON printed before the 202 and parsed again at start-up. A path no container
/// can hold (ragged knot arrays, which the engine refuses when the job runs) is kept as
/// `{id}.input.json`, the one format of earlier versions, which is still read.
struct Persist {
    dir: PathBuf,
}

/// The first 8 bytes of a saved binary input.
const INPUT_MAGIC: &[u8; 8] = b"HTSJOB1\0";

/// What a saved binary input holds beside the path.
#[derive(Serialize, Deserialize)]
struct SavedInputMeta {
    owner: String,
    submitted_ms: u64,
}

#[derive(Serialize, Deserialize)]
struct SavedInput {
    owner: String,
    submitted_ms: u64,
    input: PathInput,
}

#[derive(Serialize, Deserialize)]
struct SavedJob {
    owner: String,
    submitted_ms: u64,
    started_ms: Option<u64>,
    finished_ms: Option<u64>,
    xi: Option<f64>,
    error: Option<SavedFailure>,
    result: Option<Certificate>,
}

#[derive(Serialize, Deserialize)]
struct SavedFailure {
    code: String,
    message: String,
    field: Option<String>,
}

/// The failure codes, as the `&'static str` that [`JobFailure`] holds.
fn failure_code(code: &str) -> &'static str {
    match code {
        "invalid_input" => "invalid_input",
        "unsupported" => "unsupported",
        "over_limit" => "over_limit",
        "numerical" => "numerical",
        "cancelled" => "cancelled",
        "interrupted" => "interrupted",
        _ => "internal",
    }
}

impl Persist {
    fn binary_input_path(&self, id: &str) -> PathBuf {
        self.dir.join(format!("{id}.input.bin"))
    }

    fn json_input_path(&self, id: &str) -> PathBuf {
        self.dir.join(format!("{id}.input.json"))
    }

    fn done_path(&self, id: &str) -> PathBuf {
        self.dir.join(format!("{id}.done.cbor"))
    }

    /// Write `parts` one after the other as the file `path`.
    fn write(&self, path: &Path, parts: &[&[u8]]) -> io::Result<()> {
        let temp = path.with_extension("tmp");
        {
            use std::io::Write;
            let mut file = std::io::BufWriter::new(std::fs::File::create(&temp)?);
            for part in parts {
                file.write_all(part)?;
            }
            file.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        }
        std::fs::rename(&temp, path)?;
        crate::durability::wal::sync_dir(&self.dir)
    }

    fn save_input(&self, id: &str, saved: &SavedInput) -> io::Result<()> {
        let Ok(container) = super::binary::to_binary(&saved.input) else {
            let bytes = serde_json::to_vec(saved).map_err(io::Error::other)?;
            return self.write(&self.json_input_path(id), &[&bytes]);
        };
        let meta = serde_json::to_vec(&SavedInputMeta {
            owner: saved.owner.clone(),
            submitted_ms: saved.submitted_ms,
        })
        .map_err(io::Error::other)?;
        let length = (meta.len() as u64).to_le_bytes();
        self.write(
            &self.binary_input_path(id),
            &[INPUT_MAGIC, &length, &meta, &container],
        )
    }

    /// The saved input of `id`, in whichever of the two formats it was written.
    fn read_input(&self, id: &str) -> io::Result<SavedInput> {
        let binary = self.binary_input_path(id);
        if !binary.exists() {
            let bytes = std::fs::read(self.json_input_path(id))?;
            return serde_json::from_slice(&bytes).map_err(io::Error::other);
        }
        let bytes = std::fs::read(binary)?;
        let invalid = |what: &str| io::Error::new(io::ErrorKind::InvalidData, what.to_owned());
        let rest = bytes
            .strip_prefix(INPUT_MAGIC)
            .ok_or_else(|| invalid("not a saved input: bad magic"))?;
        let (length, rest) = rest
            .split_first_chunk::<8>()
            .ok_or_else(|| invalid("a saved input cut short"))?;
        let length = usize::try_from(u64::from_le_bytes(*length))
            .ok()
            .filter(|&n| n <= rest.len())
            .ok_or_else(|| invalid("a saved input cut short"))?;
        let (meta, container) = rest.split_at(length);
        let meta: SavedInputMeta = serde_json::from_slice(meta).map_err(io::Error::other)?;
        let input = super::binary::from_binary(container)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e.to_string()))?;
        Ok(SavedInput {
            owner: meta.owner,
            submitted_ms: meta.submitted_ms,
            input,
        })
    }

    fn remove_input(&self, id: &str) {
        let _ = std::fs::remove_file(self.binary_input_path(id));
        let _ = std::fs::remove_file(self.json_input_path(id));
    }

    fn save_done(&self, id: &str, saved: &SavedJob) -> io::Result<()> {
        let mut bytes = Vec::new();
        ciborium::into_writer(saved, &mut bytes).map_err(io::Error::other)?;
        self.write(&self.done_path(id), &[&bytes])?;
        self.remove_input(id);
        Ok(())
    }

    fn remove(&self, id: &str) {
        self.remove_input(id);
        let _ = std::fs::remove_file(self.done_path(id));
    }
}

/// What [`JobQueue::persist_in`] found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecoveredJobs {
    /// Finished jobs restored as they were.
    pub finished: usize,
    /// Unfinished jobs queued again.
    pub requeued: usize,
    /// Unfinished jobs whose input could not be read: failed, with the reason.
    pub failed: usize,
}

#[derive(Default)]
struct State {
    jobs: HashMap<String, Job>,
    queue: VecDeque<String>,
    /// Finished job ids, oldest first (the eviction order).
    finished: VecDeque<String>,
    /// Jobs on a worker right now, including deleted ones still computing.
    running: usize,
    workers_started: usize,
    shutdown: bool,
}

impl State {
    fn in_flight(&self) -> usize {
        self.queue.len() + self.running
    }
}

struct Job {
    owner: String,
    status: JobStatus,
    progress: Arc<AtomicProgress>,
    submitted_ms: u64,
    started_ms: Option<u64>,
    finished_ms: Option<u64>,
    error: Option<JobFailure>,
    result: Option<Arc<Certificate>>,
    task: Option<Task>,
    /// The submitter's span, so the worker's log lines nest under the request that asked.
    span: tracing::Span,
    waiters: Vec<oneshot::Sender<JobSnapshot>>,
    report: ReportOptions,
}

impl Job {
    fn snapshot(&self, id: &str) -> JobSnapshot {
        JobSnapshot {
            id: id.to_owned(),
            status: self.status,
            progress: self.progress.get(),
            submitted_ms: self.submitted_ms,
            started_ms: self.started_ms,
            finished_ms: self.finished_ms,
            error: self.error.clone(),
            result: self.result.clone(),
            report: self.report.clone(),
        }
    }
}

/// Progress as the bits of an `f64` in [0, 1], and the job's stop flag. For non-negative floats
/// the bit patterns order like the numbers, so `fetch_max` on the bits keeps progress monotone
/// without a lock.
struct AtomicProgress {
    bits: AtomicU64,
    cancel: AtomicBool,
}

impl AtomicProgress {
    fn new() -> Self {
        AtomicProgress {
            bits: AtomicU64::new(0f64.to_bits()),
            cancel: AtomicBool::new(false),
        }
    }

    fn get(&self) -> f64 {
        f64::from_bits(self.bits.load(Ordering::Relaxed))
    }

    fn raise_to(&self, fraction: f64) {
        if fraction.is_finite() {
            let fraction = fraction.clamp(0.0, 1.0);
            self.bits.fetch_max(fraction.to_bits(), Ordering::Relaxed);
        }
    }

    fn cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }
}

impl Progress for AtomicProgress {
    fn report(&self, fraction: f64) {
        self.raise_to(fraction);
    }

    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

impl JobQueue {
    /// A pool of `workers` threads admitting `capacity` jobs in flight (both raised to 1 if 0).
    /// Allocates only; threads start with the first job.
    pub fn new(workers: usize, capacity: usize) -> Self {
        JobQueue {
            workers: workers.max(1),
            capacity: capacity.max(1),
            limits: Limits::UNLIMITED,
            shared: Arc::new(Shared {
                state: Mutex::new(State::default()),
                work: Condvar::new(),
                keep_finished: AtomicUsize::new(DEFAULT_KEEP_FINISHED),
                observer: OnceLock::new(),
                persist: OnceLock::new(),
            }),
        }
    }

    /// Hold every job submitted with [`JobQueue::submit`] to `limits` (default: unlimited).
    pub fn with_limits(mut self, limits: Limits) -> Self {
        self.limits = limits;
        self
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Builder form of [`JobQueue::set_keep_finished`].
    pub fn with_keep_finished(self, keep_finished: usize) -> Self {
        self.set_keep_finished(keep_finished);
        self
    }

    /// Keep at most `keep_finished` finished jobs (older ones are dropped at the next finish).
    pub fn set_keep_finished(&self, keep_finished: usize) {
        self.shared
            .keep_finished
            .store(keep_finished, Ordering::Relaxed);
    }

    pub fn keep_finished(&self) -> usize {
        self.shared.keep_finished.load(Ordering::Relaxed)
    }

    /// Install the metrics hook; the first one installed stays (returns whether this one did).
    pub fn set_observer(&self, observer: Arc<dyn JobObserver>) -> bool {
        self.shared.observer.set(observer).is_ok()
    }

    /// Queue the certificate of `input` (validate it first: the job reports the engine's error
    /// as a failure, not as a refusal).
    pub fn submit(&self, input: PathInput) -> Result<JobSnapshot, JobError> {
        self.submit_as("", input)
    }

    /// [`JobQueue::submit`] for `owner`.
    pub fn submit_as(&self, owner: &str, input: PathInput) -> Result<JobSnapshot, JobError> {
        let id = uuid::Uuid::new_v4().to_string();
        let submitted_ms = now_ms();
        if let Some(persist) = self.shared.persist.get() {
            let saved = SavedInput {
                owner: owner.to_owned(),
                submitted_ms,
                input,
            };
            persist
                .save_input(&id, &saved)
                .map_err(|e| JobError::Storage {
                    message: e.to_string(),
                })?;
            let submitted = self.submit_input(id.clone(), saved, false);
            if submitted.is_err() {
                persist.remove(&id);
            }
            return submitted;
        }
        let saved = SavedInput {
            owner: owner.to_owned(),
            submitted_ms,
            input,
        };
        self.submit_input(id, saved, false)
    }

    fn submit_input(
        &self,
        id: String,
        saved: SavedInput,
        recovered: bool,
    ) -> Result<JobSnapshot, JobError> {
        let report = ReportOptions::from_input(&saved.input);
        let limits = self.limits;
        let input = saved.input;
        self.submit_owned_with(
            id,
            &saved.owner,
            saved.submitted_ms,
            Box::new(move |progress| super::certify_within(&input, progress, &limits)),
            report,
            recovered,
        )
    }

    /// Keep jobs in `dir` from now on, and bring back the jobs kept there (see the module doc).
    /// Call once, before the first submission.
    pub fn persist_in(&self, dir: &Path) -> io::Result<RecoveredJobs> {
        std::fs::create_dir_all(dir)?;
        let persist = Persist {
            dir: dir.to_owned(),
        };
        let mut inputs = Vec::new();
        let mut done = Vec::new();
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
                continue;
            };
            if let Some(id) = name.strip_suffix(".done.cbor") {
                done.push(id.to_owned());
            } else if let Some(id) = name
                .strip_suffix(".input.bin")
                .or_else(|| name.strip_suffix(".input.json"))
            {
                inputs.push(id.to_owned());
            } else if name.ends_with(".tmp") {
                let _ = std::fs::remove_file(&path);
            }
        }
        let mut report = RecoveredJobs::default();
        let mut finished: Vec<(u64, String, Job)> = Vec::new();
        for id in &done {
            let read = std::fs::read(persist.done_path(id)).and_then(|bytes| {
                ciborium::from_reader::<SavedJob, _>(&bytes[..]).map_err(io::Error::other)
            });
            match read {
                Ok(saved) => {
                    let job = Job {
                        owner: saved.owner,
                        status: if saved.result.is_some() {
                            JobStatus::Done
                        } else {
                            JobStatus::Failed
                        },
                        progress: Arc::new(AtomicProgress::new()),
                        submitted_ms: saved.submitted_ms,
                        started_ms: saved.started_ms,
                        finished_ms: saved.finished_ms,
                        error: saved.error.map(|f| JobFailure {
                            code: failure_code(&f.code),
                            message: f.message,
                            field: f.field,
                        }),
                        result: saved.result.map(Arc::new),
                        task: None,
                        span: tracing::Span::none(),
                        waiters: Vec::new(),
                        report: ReportOptions { xi: saved.xi },
                    };
                    if job.status == JobStatus::Done {
                        job.progress.raise_to(1.0);
                    }
                    finished.push((job.finished_ms.unwrap_or(0), id.clone(), job));
                }
                Err(error) => {
                    tracing::error!(job = %id, %error, "a finished certificate could not be read back");
                }
            }
        }
        finished.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
        {
            let mut state = self.lock();
            for (_, id, job) in finished {
                state.finished.push_back(id.clone());
                state.jobs.insert(id, job);
                report.finished += 1;
            }
        }
        let _ = self.shared.persist.set(persist);
        let persist = self.shared.persist.get().expect("just set");
        let mut unfinished: Vec<(u64, String, SavedInput)> = Vec::new();
        inputs.sort();
        inputs.dedup();
        for id in inputs.into_iter().filter(|id| !done.contains(id)) {
            match persist.read_input(&id) {
                Ok(saved) => unfinished.push((saved.submitted_ms, id, saved)),
                Err(error) => {
                    // Never silently gone: a failed job that says why.
                    let message = format!(
                        "the job was interrupted by a restart and its input could not be read \
                         back ({error}); submit it again"
                    );
                    let job = SavedJob {
                        owner: String::new(),
                        submitted_ms: 0,
                        started_ms: None,
                        finished_ms: Some(now_ms()),
                        xi: None,
                        error: Some(SavedFailure {
                            code: "interrupted".into(),
                            message: message.clone(),
                            field: None,
                        }),
                        result: None,
                    };
                    let _ = persist.save_done(&id, &job);
                    let mut state = self.lock();
                    state.finished.push_back(id.clone());
                    state.jobs.insert(
                        id,
                        Job {
                            owner: String::new(),
                            status: JobStatus::Failed,
                            progress: Arc::new(AtomicProgress::new()),
                            submitted_ms: 0,
                            started_ms: None,
                            finished_ms: job.finished_ms,
                            error: Some(JobFailure {
                                code: "interrupted",
                                message,
                                field: None,
                            }),
                            result: None,
                            task: None,
                            span: tracing::Span::none(),
                            waiters: Vec::new(),
                            report: ReportOptions::default(),
                        },
                    );
                    report.failed += 1;
                }
            }
        }
        unfinished.sort_by(|a, b| (a.0, &a.1).cmp(&(b.0, &b.1)));
        for (_, id, saved) in unfinished {
            match self.submit_input(id.clone(), saved, true) {
                Ok(_) => report.requeued += 1,
                Err(error) => {
                    tracing::error!(job = %id, %error, "an unfinished certificate could not be queued again");
                }
            }
        }
        Ok(report)
    }

    /// Queue any task (the pool does not care what computes the certificate).
    pub fn submit_task(&self, task: Task) -> Result<JobSnapshot, JobError> {
        self.submit_task_with(task, ReportOptions::default())
    }

    /// Queue a task with the report options to keep beside its result.
    pub fn submit_task_with(
        &self,
        task: Task,
        report: ReportOptions,
    ) -> Result<JobSnapshot, JobError> {
        self.submit_owned("", task, report)
    }

    fn submit_owned(
        &self,
        owner: &str,
        task: Task,
        report: ReportOptions,
    ) -> Result<JobSnapshot, JobError> {
        let id = uuid::Uuid::new_v4().to_string();
        self.submit_owned_with(id, owner, now_ms(), task, report, false)
    }

    /// Queue `task` as job `id`; a recovered job is queued even past the capacity (it was
    /// admitted under it before the restart).
    fn submit_owned_with(
        &self,
        id: String,
        owner: &str,
        submitted_ms: u64,
        task: Task,
        report: ReportOptions,
        recovered: bool,
    ) -> Result<JobSnapshot, JobError> {
        let (snapshot, in_flight) = {
            let mut state = self.lock();
            if state.shutdown {
                return Err(JobError::ShuttingDown);
            }
            let in_flight = state.in_flight();
            if in_flight >= self.capacity && !recovered {
                drop(state);
                self.notify_outcome(JobOutcome::Refused, None);
                return Err(JobError::QueueFull {
                    capacity: self.capacity,
                    in_flight,
                });
            }
            self.start_workers(&mut state)?;
            let job = Job {
                owner: owner.to_owned(),
                status: JobStatus::Queued,
                progress: Arc::new(AtomicProgress::new()),
                submitted_ms,
                started_ms: None,
                finished_ms: None,
                error: None,
                result: None,
                task: Some(task),
                span: tracing::Span::current(),
                waiters: Vec::new(),
                report,
            };
            let snapshot = job.snapshot(&id);
            state.jobs.insert(id.clone(), job);
            state.queue.push_back(id);
            (snapshot, state.in_flight())
        };
        tracing::info!(job = %snapshot.id, in_flight, "certificate job queued");
        self.shared.work.notify_one();
        self.notify_in_flight(in_flight);
        Ok(snapshot)
    }

    /// The job's current state, or `None` if unknown (never submitted, deleted or dropped).
    pub fn get(&self, id: &str) -> Option<JobSnapshot> {
        let state = self.lock();
        state.jobs.get(id).map(|job| job.snapshot(id))
    }

    /// [`JobQueue::get`] of `owner`'s job only.
    pub fn get_as(&self, owner: &str, id: &str) -> Option<JobSnapshot> {
        let state = self.lock();
        state
            .jobs
            .get(id)
            .filter(|job| job.owner == owner)
            .map(|job| job.snapshot(id))
    }

    /// [`JobQueue::delete`] of `owner`'s job only (false for another owner's).
    pub fn delete_as(&self, owner: &str, id: &str) -> bool {
        self.delete_if(id, |job| job.owner == owner)
    }

    /// [`JobQueue::subscribe`] to `owner`'s job only.
    pub fn subscribe_as(&self, owner: &str, id: &str) -> Option<oneshot::Receiver<JobSnapshot>> {
        self.subscribe_if(id, |job| job.owner == owner)
    }

    /// Forget a job. A queued one never runs; a running one is asked to stop, and its worker
    /// frees at the engine's next checkpoint (a fraction of a second on the benchmark paths).
    /// Returns false if the job was unknown.
    pub fn delete(&self, id: &str) -> bool {
        self.delete_if(id, |_| true)
    }

    fn delete_if(&self, id: &str, allowed: impl FnOnce(&Job) -> bool) -> bool {
        let (removed, in_flight) = {
            let mut state = self.lock();
            if !state.jobs.get(id).is_some_and(allowed) {
                return false;
            }
            let Some(job) = state.jobs.remove(id) else {
                return false;
            };
            match job.status {
                JobStatus::Queued => state.queue.retain(|queued| queued != id),
                JobStatus::Done | JobStatus::Failed => state.finished.retain(|done| done != id),
                // The worker stops at the next checkpoint and finds the job gone.
                JobStatus::Running => job.progress.cancel(),
            }
            (job, state.in_flight())
        };
        if let Some(persist) = self.shared.persist.get() {
            persist.remove(id);
        }
        if removed.status == JobStatus::Queued {
            self.notify_outcome(JobOutcome::Cancelled, None);
        }
        self.notify_in_flight(in_flight);
        // Waiters see their channel closed: the job is gone.
        drop(removed);
        true
    }

    /// A channel that yields the job's snapshot once it is finished (at once if it already
    /// is). `None` if the job is unknown. Works from async code without blocking a thread.
    pub fn subscribe(&self, id: &str) -> Option<oneshot::Receiver<JobSnapshot>> {
        self.subscribe_if(id, |_| true)
    }

    fn subscribe_if(
        &self,
        id: &str,
        allowed: impl FnOnce(&Job) -> bool,
    ) -> Option<oneshot::Receiver<JobSnapshot>> {
        let mut state = self.lock();
        let job = state.jobs.get_mut(id).filter(|job| allowed(job))?;
        let (tx, rx) = oneshot::channel();
        if job.status.is_finished() {
            let _ = tx.send(job.snapshot(id));
        } else {
            job.waiters.push(tx);
        }
        Some(rx)
    }

    /// Jobs queued or running now.
    pub fn in_flight(&self) -> usize {
        self.lock().in_flight()
    }

    /// Jobs known to the pool (in flight and kept finished ones).
    pub fn len(&self) -> usize {
        self.lock().jobs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        lock(&self.shared)
    }

    fn start_workers(&self, state: &mut State) -> Result<(), JobError> {
        while state.workers_started < self.workers {
            let shared = Arc::clone(&self.shared);
            std::thread::Builder::new()
                .name(format!("htsched-cert-{}", state.workers_started))
                .spawn(move || worker(shared))
                .map_err(|e| JobError::WorkerSpawn {
                    message: e.to_string(),
                })?;
            state.workers_started += 1;
        }
        Ok(())
    }

    fn notify_in_flight(&self, jobs: usize) {
        if let Some(observer) = self.shared.observer.get() {
            observer.in_flight(jobs);
        }
    }

    fn notify_outcome(&self, outcome: JobOutcome, seconds: Option<f64>) {
        if let Some(observer) = self.shared.observer.get() {
            observer.outcome(outcome, seconds);
        }
    }
}

impl JobQueue {
    /// Stop: queued jobs are dropped (their waiters see the channel close), running ones are
    /// asked to stop and end at the engine's next checkpoint; the workers exit once idle and
    /// `submit` refuses from now on. Called when the server shuts down, and on drop.
    pub fn shutdown(&self) {
        let (dropped, running, in_flight) = {
            let mut state = self.lock();
            state.shutdown = true;
            let queued = std::mem::take(&mut state.queue);
            let dropped: Vec<Job> = queued
                .iter()
                .filter_map(|id| state.jobs.remove(id))
                .collect();
            let mut running = 0;
            for job in state.jobs.values() {
                if job.status == JobStatus::Running {
                    job.progress.cancel();
                    running += 1;
                }
            }
            (dropped, running, state.in_flight())
        };
        self.shared.work.notify_all();
        if !dropped.is_empty() || running > 0 {
            tracing::info!(
                dropped = dropped.len(),
                running,
                "certificate pool stopping: queued jobs dropped, running ones cancelled"
            );
        }
        for _ in &dropped {
            self.notify_outcome(JobOutcome::Cancelled, None);
        }
        self.notify_in_flight(in_flight);
    }
}

impl Drop for JobQueue {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// A poisoned lock only means a thread panicked while holding it; every update below leaves the
/// state consistent before anything can panic, so carry on with it.
fn lock(shared: &Shared) -> MutexGuard<'_, State> {
    shared
        .state
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Write a finished job's outcome before it shows as finished, so what a client saw finished
/// survives a crash. A job stopped by the server's shutdown keeps only its input: it runs again
/// after the restart. A job deleted meanwhile leaves nothing.
fn persist_outcome(
    shared: &Shared,
    persist: &Persist,
    id: &str,
    result: Option<&Certificate>,
    error: Option<&JobFailure>,
    finished_ms: u64,
) {
    let saved = {
        let state = lock(shared);
        let Some(job) = state.jobs.get(id) else {
            persist.remove(id);
            return;
        };
        if state.shutdown && error.is_some_and(|e| e.code == "cancelled") {
            return;
        }
        SavedJob {
            owner: job.owner.clone(),
            submitted_ms: job.submitted_ms,
            started_ms: job.started_ms,
            finished_ms: Some(finished_ms),
            xi: job.report.xi,
            error: error.map(|e| SavedFailure {
                code: e.code.to_owned(),
                message: e.message.clone(),
                field: e.field.clone(),
            }),
            result: None,
        }
    };
    let saved = SavedJob {
        result: result.cloned(),
        ..saved
    };
    if let Err(error) = persist.save_done(id, &saved) {
        tracing::error!(job = %id, %error, "a finished certificate could not be written; it runs again after a restart");
    }
}

fn worker(shared: Arc<Shared>) {
    loop {
        let (id, task, progress, span) = {
            let mut state = lock(&shared);
            loop {
                if state.shutdown {
                    return;
                }
                if let Some(id) = state.queue.pop_front() {
                    let job = state
                        .jobs
                        .get_mut(&id)
                        .expect("a queued id names a kept job");
                    job.status = JobStatus::Running;
                    job.started_ms = Some(now_ms());
                    let task = job.task.take().expect("a queued job still has its task");
                    let picked = (id.clone(), task, job.progress.clone(), job.span.clone());
                    state.running += 1;
                    break picked;
                }
                state = shared
                    .work
                    .wait(state)
                    .unwrap_or_else(|poisoned| poisoned.into_inner());
            }
        };
        let job_span = tracing::info_span!(parent: &span, "certificate_job", job = %id);
        let started = Instant::now();
        let outcome = job_span.in_scope(|| {
            tracing::info!("certificate job started");
            catch_unwind(AssertUnwindSafe(|| task(progress.as_ref())))
        });
        let seconds = started.elapsed().as_secs_f64();
        let (result, error) = match outcome {
            Ok(Ok(certificate)) => (Some(Arc::new(certificate)), None),
            Ok(Err(error)) => (None, Some(JobFailure::from(error))),
            Err(panic) => {
                let detail = panic
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_owned())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "non-string panic".to_owned());
                job_span.in_scope(|| tracing::error!(%detail, "certificate engine panicked"));
                (
                    None,
                    Some(JobFailure {
                        code: "internal",
                        message: "internal error in the certificate engine (see the server log)"
                            .to_owned(),
                        field: None,
                    }),
                )
            }
        };
        let keep = shared.keep_finished.load(Ordering::Relaxed);
        // one reading, so the job served now and the job read back after a restart agree
        let finished_ms = now_ms();
        if let Some(persist) = shared.persist.get() {
            persist_outcome(
                &shared,
                persist,
                &id,
                result.as_deref(),
                error.as_ref(),
                finished_ms,
            );
        }
        let (outcome, waiters, snapshot, in_flight) = {
            let mut state = lock(&shared);
            state.running -= 1;
            match state.jobs.get_mut(&id) {
                None => (JobOutcome::Cancelled, Vec::new(), None, state.in_flight()),
                Some(job) => {
                    let outcome = if result.is_some() {
                        progress.raise_to(1.0);
                        job.status = JobStatus::Done;
                        JobOutcome::Done
                    } else {
                        job.status = JobStatus::Failed;
                        JobOutcome::Failed
                    };
                    job.finished_ms = Some(finished_ms);
                    job.result = result;
                    job.error = error;
                    let waiters = std::mem::take(&mut job.waiters);
                    let snapshot = job.snapshot(&id);
                    state.finished.push_back(id.clone());
                    while state.finished.len() > keep {
                        if let Some(oldest) = state.finished.pop_front() {
                            state.jobs.remove(&oldest);
                            if let Some(persist) = shared.persist.get() {
                                persist.remove(&oldest);
                            }
                        }
                    }
                    (outcome, waiters, Some(snapshot), state.in_flight())
                }
            }
        };
        job_span.in_scope(|| {
            tracing::info!(
                outcome = outcome.as_str(),
                seconds,
                "certificate job finished"
            );
        });
        if let Some(snapshot) = snapshot {
            for waiter in waiters {
                let _ = waiter.send(snapshot.clone());
            }
        }
        if let Some(observer) = shared.observer.get() {
            observer.outcome(outcome, Some(seconds));
            observer.in_flight(in_flight);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::certify::report::fixture;
    use std::sync::mpsc;
    use std::time::Duration;

    /// A task that reports progress and then blocks until the test releases it.
    fn gated(release: mpsc::Receiver<()>, reported: mpsc::Sender<()>) -> Task {
        Box::new(move |progress| {
            progress.report(0.25);
            let _ = reported.send(());
            let _ = release.recv();
            progress.report(0.75);
            Ok(fixture::certificate())
        })
    }

    fn instant_ok() -> Task {
        Box::new(|_| Ok(fixture::certificate()))
    }

    fn wait_until(mut done: impl FnMut() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(10);
        while !done() {
            assert!(Instant::now() < deadline, "condition not reached in 10 s");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn finished(queue: &JobQueue, id: &str) -> JobSnapshot {
        let rx = queue.subscribe(id).expect("job is known");
        rx.blocking_recv().expect("job finishes")
    }

    #[derive(Default)]
    struct Recorder {
        outcomes: Mutex<Vec<&'static str>>,
        depth: AtomicUsize,
    }
    impl JobObserver for Recorder {
        fn in_flight(&self, jobs: usize) {
            self.depth.store(jobs, Ordering::SeqCst);
        }
        fn outcome(&self, outcome: JobOutcome, _seconds: Option<f64>) {
            self.outcomes.lock().unwrap().push(outcome.as_str());
        }
    }

    #[test]
    fn a_job_goes_from_queued_through_running_to_done_with_growing_progress() {
        let queue = JobQueue::new(1, 4);
        let (release, gate) = mpsc::channel();
        let (reported, started) = mpsc::channel();
        let job = queue.submit_task(gated(gate, reported)).unwrap();
        assert_eq!(job.status, JobStatus::Queued);
        assert_eq!(job.progress, 0.0);
        started.recv().unwrap();
        let running = queue.get(&job.id).unwrap();
        assert_eq!(running.status, JobStatus::Running);
        assert_eq!(running.progress, 0.25);
        assert!(running.started_ms.is_some() && running.finished_ms.is_none());
        release.send(()).unwrap();
        let done = finished(&queue, &job.id);
        assert_eq!(done.status, JobStatus::Done);
        assert_eq!(done.progress, 1.0);
        assert!(done.result.is_some() && done.error.is_none());
        assert!(done.submitted_ms <= done.started_ms.unwrap());
        assert!(done.started_ms.unwrap() <= done.finished_ms.unwrap());
        assert_eq!(queue.in_flight(), 0);
    }

    #[test]
    fn the_pool_refuses_past_its_capacity_and_accepts_again_once_it_drains() {
        let queue = JobQueue::new(1, 2);
        let recorder = Arc::new(Recorder::default());
        assert!(queue.set_observer(recorder.clone()));
        let (release, gate) = mpsc::channel();
        let (reported, started) = mpsc::channel();
        let first = queue.submit_task(gated(gate, reported)).unwrap();
        started.recv().unwrap();
        let second = queue.submit_task(instant_ok()).unwrap();
        assert_eq!(queue.get(&second.id).unwrap().status, JobStatus::Queued);
        assert_eq!(recorder.depth.load(Ordering::SeqCst), 2);
        let refused = queue.submit_task(instant_ok()).unwrap_err();
        assert_eq!(
            refused,
            JobError::QueueFull {
                capacity: 2,
                in_flight: 2
            }
        );
        release.send(()).unwrap();
        finished(&queue, &first.id);
        finished(&queue, &second.id);
        wait_until(|| queue.in_flight() == 0);
        let third = queue.submit_task(instant_ok()).unwrap();
        assert_eq!(finished(&queue, &third.id).status, JobStatus::Done);
        wait_until(|| recorder.outcomes.lock().unwrap().len() == 4);
        let mut outcomes = recorder.outcomes.lock().unwrap().clone();
        outcomes.sort_unstable();
        assert_eq!(outcomes, ["done", "done", "done", "refused"]);
    }

    #[test]
    fn an_engine_error_fails_the_job_with_the_field_named() {
        let queue = JobQueue::new(1, 1);
        let job = queue
            .submit_task(Box::new(|_| {
                Err(CertifyError::InvalidInput {
                    field: "path.knots[1].tau".into(),
                    message: "τ must increase".into(),
                })
            }))
            .unwrap();
        let failed = finished(&queue, &job.id);
        assert_eq!(failed.status, JobStatus::Failed);
        assert!(failed.result.is_none());
        let error = failed.error.unwrap();
        assert_eq!(error.code, "invalid_input");
        assert_eq!(error.field.as_deref(), Some("path.knots[1].tau"));
        assert!(error.message.contains("τ must increase"));
    }

    #[test]
    fn a_panicking_engine_fails_the_job_and_the_worker_keeps_serving() {
        let queue = JobQueue::new(1, 1);
        let job = queue
            .submit_task(Box::new(|_| panic!("engine bug")))
            .unwrap();
        let failed = finished(&queue, &job.id);
        assert_eq!(failed.status, JobStatus::Failed);
        assert_eq!(failed.error.unwrap().code, "internal");
        wait_until(|| queue.in_flight() == 0);
        let next = queue.submit_task(instant_ok()).unwrap();
        assert_eq!(finished(&queue, &next.id).status, JobStatus::Done);
    }

    #[test]
    fn deleting_a_queued_job_frees_its_slot_and_it_never_runs() {
        let queue = JobQueue::new(1, 2);
        let (release, gate) = mpsc::channel();
        let (reported, started) = mpsc::channel();
        let first = queue.submit_task(gated(gate, reported)).unwrap();
        started.recv().unwrap();
        let ran = Arc::new(AtomicUsize::new(0));
        let ran_in_task = ran.clone();
        let queued = queue
            .submit_task(Box::new(move |_| {
                ran_in_task.fetch_add(1, Ordering::SeqCst);
                Ok(fixture::certificate())
            }))
            .unwrap();
        let waiter = queue.subscribe(&queued.id).unwrap();
        assert!(queue.delete(&queued.id));
        assert!(queue.get(&queued.id).is_none());
        assert!(
            waiter.blocking_recv().is_err(),
            "the waiter learns it is gone"
        );
        assert_eq!(queue.in_flight(), 1);
        assert!(!queue.delete(&queued.id), "a second delete finds nothing");
        release.send(()).unwrap();
        finished(&queue, &first.id);
        assert_eq!(ran.load(Ordering::SeqCst), 0);
    }

    #[test]
    fn deleting_a_running_job_discards_its_result_but_keeps_its_slot_until_it_stops() {
        let queue = JobQueue::new(1, 1);
        let recorder = Arc::new(Recorder::default());
        queue.set_observer(recorder.clone());
        let (release, gate) = mpsc::channel();
        let (reported, started) = mpsc::channel();
        let job = queue.submit_task(gated(gate, reported)).unwrap();
        started.recv().unwrap();
        assert!(queue.delete(&job.id));
        assert!(queue.get(&job.id).is_none());
        assert!(matches!(
            queue.submit_task(instant_ok()),
            Err(JobError::QueueFull { .. })
        ));
        release.send(()).unwrap();
        wait_until(|| queue.in_flight() == 0);
        assert!(queue.get(&job.id).is_none(), "the result was discarded");
        assert!(queue.is_empty());
        wait_until(|| recorder.outcomes.lock().unwrap().contains(&"cancelled"));
    }

    #[test]
    fn a_running_job_that_checks_for_cancellation_stops_when_deleted() {
        let queue = JobQueue::new(1, 1);
        let recorder = Arc::new(Recorder::default());
        queue.set_observer(recorder.clone());
        let (reported, started) = mpsc::channel();
        // runs until asked to stop (or fails the test after a minute)
        let task: Task = Box::new(move |progress| {
            let _ = reported.send(());
            let deadline = Instant::now() + Duration::from_secs(60);
            while Instant::now() < deadline {
                crate::certify::checkpoint(progress)?;
                std::thread::sleep(Duration::from_millis(2));
            }
            Ok(fixture::certificate())
        });
        let job = queue.submit_task(task).unwrap();
        started.recv().unwrap();
        assert!(queue.delete(&job.id));
        wait_until(|| queue.in_flight() == 0);
        wait_until(|| recorder.outcomes.lock().unwrap().contains(&"cancelled"));
        let next = queue.submit_task(instant_ok()).unwrap();
        assert_eq!(finished(&queue, &next.id).status, JobStatus::Done);
    }

    #[test]
    fn the_engine_stops_at_a_checkpoint_once_cancelled() {
        /// Cancelled after `after` progress reports.
        struct CancelAfter {
            reports: AtomicUsize,
            after: usize,
        }
        impl Progress for CancelAfter {
            fn report(&self, _fraction: f64) {
                self.reports.fetch_add(1, Ordering::SeqCst);
            }
            fn cancelled(&self) -> bool {
                self.reports.load(Ordering::SeqCst) >= self.after
            }
        }
        let path = crate::certify::ring_example(crate::certify::RingRegime::Kink, 12, 11).unwrap();
        for after in [1, 3] {
            let progress = CancelAfter {
                reports: AtomicUsize::new(0),
                after,
            };
            let outcome = crate::certify::certify(&path, &progress);
            assert!(
                matches!(outcome, Err(CertifyError::Cancelled)),
                "{outcome:?}"
            );
        }
        let whole = crate::certify::certify(&path, &crate::certify::NoProgress);
        assert!(whole.is_ok());
    }

    #[test]
    fn an_owner_sees_and_deletes_only_its_own_jobs() {
        let queue = JobQueue::new(1, 4);
        let input = crate::certify::ring_example(crate::certify::RingRegime::Kink, 4, 3).unwrap();
        let job = queue.submit_as("team-a", input).unwrap();
        assert!(queue.get_as("team-a", &job.id).is_some());
        assert!(queue.get_as("team-b", &job.id).is_none());
        assert!(queue.get_as("", &job.id).is_none());
        assert!(queue.subscribe_as("team-b", &job.id).is_none());
        assert!(!queue.delete_as("team-b", &job.id));
        let done = queue
            .subscribe_as("team-a", &job.id)
            .unwrap()
            .blocking_recv()
            .unwrap();
        assert_eq!(done.status, JobStatus::Done);
        assert!(queue.delete_as("team-a", &job.id));
        assert!(queue.get(&job.id).is_none());
    }

    #[test]
    fn only_the_newest_finished_jobs_are_kept() {
        let queue = JobQueue::new(1, 1).with_keep_finished(2);
        let ids: Vec<String> = (0..4)
            .map(|_| {
                let job = queue.submit_task(instant_ok()).unwrap();
                finished(&queue, &job.id);
                wait_until(|| queue.in_flight() == 0);
                job.id
            })
            .collect();
        assert!(queue.get(&ids[0]).is_none());
        assert!(queue.get(&ids[1]).is_none());
        assert_eq!(queue.get(&ids[2]).unwrap().status, JobStatus::Done);
        assert_eq!(queue.get(&ids[3]).unwrap().status, JobStatus::Done);
        assert_eq!(queue.len(), 2);
    }

    #[test]
    fn several_workers_run_jobs_at_the_same_time() {
        let queue = JobQueue::new(2, 2);
        let (release_a, gate_a) = mpsc::channel();
        let (release_b, gate_b) = mpsc::channel();
        let (reported, started) = mpsc::channel();
        let a = queue.submit_task(gated(gate_a, reported.clone())).unwrap();
        let b = queue.submit_task(gated(gate_b, reported)).unwrap();
        // Both report before either is released: they run concurrently.
        started.recv_timeout(Duration::from_secs(10)).unwrap();
        started.recv_timeout(Duration::from_secs(10)).unwrap();
        release_a.send(()).unwrap();
        release_b.send(()).unwrap();
        assert_eq!(finished(&queue, &a.id).status, JobStatus::Done);
        assert_eq!(finished(&queue, &b.id).status, JobStatus::Done);
    }

    #[test]
    fn progress_never_goes_back_and_ignores_nonsense() {
        let progress = AtomicProgress::new();
        progress.report(0.5);
        progress.report(0.2);
        assert_eq!(progress.get(), 0.5);
        progress.report(f64::NAN);
        progress.report(-3.0);
        assert_eq!(progress.get(), 0.5);
        progress.report(7.0);
        assert_eq!(progress.get(), 1.0);
    }

    #[test]
    fn zero_workers_or_capacity_are_raised_to_one_so_jobs_still_run() {
        let queue = JobQueue::new(0, 0);
        assert_eq!((queue.workers, queue.capacity), (1, 1));
        let job = queue.submit_task(instant_ok()).unwrap();
        assert_eq!(finished(&queue, &job.id).status, JobStatus::Done);
    }

    #[test]
    fn finished_jobs_survive_a_restart_and_unfinished_ones_come_back_queued() {
        let dir = tempfile::tempdir().unwrap();
        let input = || crate::certify::testing::random_dense_path(3, 4, 2, 3);
        let queue = JobQueue::new(1, 4);
        assert_eq!(
            queue.persist_in(dir.path()).unwrap(),
            RecoveredJobs::default()
        );
        let done = queue.submit_as("team-a", input()).unwrap();
        let done = finished(&queue, &done.id);
        assert_eq!(done.status, JobStatus::Done);
        // A job that never finished: its input is there, its outcome is not (a crash).
        let saved = SavedInput {
            owner: "team-b".into(),
            submitted_ms: 5,
            input: input(),
        };
        let persist = queue.shared.persist.get().unwrap();
        persist.save_input("pending", &saved).unwrap();
        assert!(
            persist.binary_input_path("pending").exists(),
            "a path is kept as the binary container"
        );
        let back = persist.read_input("pending").unwrap();
        assert_eq!((back.owner.as_str(), back.submitted_ms), ("team-b", 5));
        assert_eq!(
            serde_json::to_value(&back.input).unwrap(),
            serde_json::to_value(input()).unwrap(),
            "the container gives back the very input"
        );
        // Ragged knot arrays fit no container: kept as JSON, and the engine refuses them.
        let mut ragged = input();
        match &mut ragged.path {
            crate::certify::PathSpec::Knots { knots, .. }
            | crate::certify::PathSpec::Samples { knots } => knots[0].rewards[1].pop(),
        };
        let ragged = SavedInput {
            owner: "team-b".into(),
            submitted_ms: 6,
            input: ragged,
        };
        persist.save_input("ragged", &ragged).unwrap();
        assert!(persist.json_input_path("ragged").exists());
        std::fs::write(persist.json_input_path("unreadable"), b"{not json").unwrap();
        let mut cut = std::fs::read(persist.binary_input_path("pending")).unwrap();
        cut.truncate(cut.len() - 8);
        std::fs::write(persist.binary_input_path("cut"), cut).unwrap();
        drop(queue);

        let again = JobQueue::new(1, 4);
        let report = again.persist_in(dir.path()).unwrap();
        assert_eq!(
            report,
            RecoveredJobs {
                finished: 1,
                requeued: 2,
                failed: 2
            }
        );
        let back = again
            .get_as("team-a", &done.id)
            .expect("the finished job is back");
        assert_eq!(back.status, JobStatus::Done);
        assert_eq!(
            serde_json::to_value(back.result.as_deref().unwrap()).unwrap(),
            serde_json::to_value(done.result.as_deref().unwrap()).unwrap()
        );
        assert_eq!(back.report, done.report);
        assert!(
            again.get_as("team-b", &done.id).is_none(),
            "owners are kept"
        );
        let rerun = finished(&again, "pending");
        assert_eq!(
            rerun.status,
            JobStatus::Done,
            "the unfinished job ran again"
        );
        let refused = finished(&again, "ragged");
        assert_eq!(refused.status, JobStatus::Failed);
        assert_eq!(refused.error.unwrap().code, "invalid_input");
        for id in ["unreadable", "cut"] {
            let lost = again.get(id).unwrap();
            assert_eq!(lost.status, JobStatus::Failed, "{id}");
            assert_eq!(lost.error.unwrap().code, "interrupted", "{id}");
        }
        // A deleted job leaves nothing behind.
        assert!(again.delete_as("team-a", &done.id));
        drop(again);
        let third = JobQueue::new(1, 4);
        let report = third.persist_in(dir.path()).unwrap();
        assert_eq!((report.finished, report.requeued), (4, 0));
        assert!(third.get(&done.id).is_none());
    }
}
