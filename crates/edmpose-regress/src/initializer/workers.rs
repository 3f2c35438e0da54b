//! The initializer's helper threads: a batch of independent hypotheses (the starts' poses,
//! their fits, the basin hops' cameras and fits, the rescue's fits) split in contiguous shares over the calling thread and
//! persistent helpers, each with its own copy of the initializer, so that the results, put
//! back in order, are the ones one thread gives, bit for bit (tested). A helper is handed its
//! share and its inputs by swapping owned buffers under a lock (futexes on Linux): nothing
//! is allocated per call once the buffers have grown.

use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};

use super::hypotheses::Pnp;
use super::*;

/// The most threads a batch is spread over (a batch is 10–100 hypotheses of 10–100 µs: more
/// would cost more in handing over than it saves).
pub const MAX_INIT_THREADS: usize = 4;

/// What a share computes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) enum JobKind {
    /// Each start's camera by full PnP, then (with `flip_hypotheses`) each free joint's
    /// depth flip and its camera: the posed starts, in order.
    #[default]
    Poses,
    /// Each start (joints and camera) fitted to the keypoints: joints, camera and RMS.
    Fits,
    /// Each start's camera by closed-form PnP ([`Pnp::ClosedForm`]): the start at it with
    /// score 0, or (no pose) at the identity with score NaN.
    ClosedPoses,
}

/// A share of a batch and its inputs (owned copies), and where its results come back.
#[derive(Debug, Default)]
pub(super) struct Job {
    pub kind: JobKind,
    pub config: InitializerConfig,
    pub pixels: Vec<Option<Vector2<f64>>>,
    pub intrinsics: Option<PinholeIntrinsics>,
    pub camera: Option<Isometry3<f64>>,
    pub options: FitOptions,
    pub slot: usize,
    pub starts: StateList,
    pub out: StateList,
    /// A fit's error (the batch fails), or the last start no pose was found for (a start
    /// dropped: the batch fails only if every start is).
    pub error: Option<InitError>,
    /// A helper panicked on this share.
    pub panicked: bool,
}

/// A helper's handoff: `Idle` → (caller) `Ready` → (helper takes the job) `Busy` → `Done`
/// → (caller takes the results) `Idle`; `Exit` ends the thread.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
enum State {
    #[default]
    Idle,
    Ready,
    Busy,
    Done,
    Exit,
}

#[derive(Debug, Default)]
struct Shared {
    state: State,
    job: Job,
}

#[derive(Debug, Default)]
struct Handoff {
    shared: Mutex<Shared>,
    changed: Condvar,
}

fn lock(m: &Mutex<Shared>) -> MutexGuard<'_, Shared> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Handoff {
    /// The shared slot, once `stop(state)` no longer holds (waiting on the condition
    /// variable meanwhile).
    fn wait_while(&self, stop: impl FnMut(&mut Shared) -> bool) -> MutexGuard<'_, Shared> {
        self.changed
            .wait_while(lock(&self.shared), stop)
            .unwrap_or_else(PoisonError::into_inner)
    }
}

/// One persistent helper thread with its own initializer.
#[derive(Debug)]
struct Helper {
    handoff: Arc<Handoff>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Helper {
    fn spawn(mut init: Initializer, k: usize) -> std::io::Result<Self> {
        let handoff = Arc::new(Handoff::default());
        let theirs = Arc::clone(&handoff);
        let thread = std::thread::Builder::new()
            .name(format!("edmpose-init-{k}"))
            .spawn(move || {
                let mut local = Job::default();
                loop {
                    {
                        let mut s = theirs
                            .wait_while(|s| s.state != State::Ready && s.state != State::Exit);
                        if s.state == State::Exit {
                            return;
                        }
                        std::mem::swap(&mut s.job, &mut local);
                        s.state = State::Busy;
                    }
                    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        init.run_job(&mut local);
                    }));
                    local.panicked = run.is_err();
                    let mut s = lock(&theirs.shared);
                    std::mem::swap(&mut s.job, &mut local);
                    s.state = State::Done;
                    theirs.changed.notify_all();
                }
            })?;
        Ok(Self {
            handoff,
            thread: Some(thread),
        })
    }

    /// Hand `job` over (it comes back, with its results, from [`Self::finish`]). A share
    /// handed over before and never taken back (its caller unwound) is waited for and
    /// dropped first, so that its results cannot be taken for this one's.
    fn start(&self, job: &mut Job) {
        let mut s = self
            .handoff
            .wait_while(|s| s.state == State::Ready || s.state == State::Busy);
        std::mem::swap(&mut s.job, job);
        s.state = State::Ready;
        self.handoff.changed.notify_all();
    }

    /// Wait for the share handed over last and take it back into `job`.
    fn finish(&self, job: &mut Job) {
        let mut s = self.handoff.wait_while(|s| s.state != State::Done);
        std::mem::swap(&mut s.job, job);
        s.state = State::Idle;
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        lock(&self.handoff.shared).state = State::Exit;
        self.handoff.changed.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The helpers of one initializer and their jobs' buffers. A clone has none (its
/// initializer starts its own when it first needs them).
#[derive(Debug, Default)]
pub(super) struct Workers {
    helpers: Vec<Helper>,
    jobs: Vec<Job>,
    /// A helper could not be started: the batches stay on fewer threads (not tried again
    /// for every batch).
    spawn_failed: bool,
}

impl Clone for Workers {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl Initializer {
    /// Threads a batch is spread over: `config.threads` (0: one per core), at most
    /// [`MAX_INIT_THREADS`].
    pub(super) fn batch_threads(&self) -> usize {
        // The core count once per process (`available_parallelism` reads the cgroup's quota
        // from files: it allocates).
        static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
        let t = match self.config.threads {
            0 => *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
            t => t,
        };
        t.clamp(1, MAX_INIT_THREADS)
    }

    /// Start (or stop) helpers until there are `threads − 1`; a helper that cannot be
    /// started leaves the batches to fewer threads (the same results).
    fn ensure_helpers(&mut self, threads: usize) {
        let want = threads - 1;
        if self.workers.helpers.len() > want {
            self.workers.helpers.truncate(want);
        }
        while self.workers.helpers.len() < want && !self.workers.spawn_failed {
            let mut copy = self.clone();
            copy.config.threads = 1;
            match Helper::spawn(copy, self.workers.helpers.len() + 1) {
                Ok(h) => self.workers.helpers.push(h),
                Err(_) => self.workers.spawn_failed = true,
            }
        }
        self.workers
            .jobs
            .resize_with(self.workers.helpers.len(), Job::default);
    }

    /// Run `kind` over every entry of `starts` into `out` (in order, as one thread would),
    /// spread over the batch threads. Returns the last error of a start dropped (`Poses`:
    /// `out` is empty only when every start was); a fit's error fails the batch.
    pub(super) fn run_batch(
        &mut self,
        kind: JobKind,
        slot: usize,
        starts: &StateList,
        input: &KeypointInput,
        options: &FitOptions,
        out: &mut StateList,
    ) -> Result<Option<InitError>, InitError> {
        let n = starts.len();
        let dof = self.model.dof();
        // The helpers the configuration asks for (kept when a batch is too small to use
        // them all: starting a thread allocates), then as many as the batch has entries.
        let configured = self.batch_threads();
        self.ensure_helpers(configured);
        let threads = configured.min(n.max(1));
        let helpers = (self.workers.helpers.len())
            .min(self.workers.jobs.len())
            .min(threads.saturating_sub(1));
        let shares = helpers + 1;
        let cut = |j: usize| j * n / shares;
        let mut jobs = std::mem::take(&mut self.workers.jobs);
        for (j, job) in jobs.iter_mut().take(helpers).enumerate() {
            job.kind = kind;
            job.config.clone_from(&self.config);
            job.pixels.clear();
            job.pixels.extend_from_slice(input.pixels);
            job.intrinsics = Some(*input.intrinsics);
            job.camera = input.camera_from_base;
            // (`FitOptions`' derived `clone_from` would allocate its joint flags anew.)
            job.options.free_joints.clear();
            job.options
                .free_joints
                .extend_from_slice(&options.free_joints);
            job.options.free_pose = options.free_pose;
            job.options.iterations = options.iterations;
            job.slot = slot;
            job.starts.reset(dof);
            for k in cut(j + 1)..cut(j + 2) {
                job.starts
                    .push_scored(starts.joints(k), starts.pose(k), starts.score(k));
            }
            job.out.reset(dof);
            job.error = None;
            job.panicked = false;
            self.workers.helpers[j].start(job);
        }
        out.reset(dof);
        let mine = self.run_share(kind, slot, starts, 0..cut(1), input, options, out);
        for (j, job) in jobs.iter_mut().take(helpers).enumerate() {
            self.workers.helpers[j].finish(job);
        }
        // Put together in order: the first fit's error fails the batch; a dropped start's
        // error is the last one's.
        let mut last_dropped = match mine {
            Err(e) => {
                self.workers.jobs = jobs;
                return Err(e);
            }
            Ok(d) => d,
        };
        let mut failed = None;
        for job in jobs.iter_mut().take(helpers) {
            if job.panicked {
                failed.get_or_insert(InitError::Worker);
                continue;
            }
            match job.error.take() {
                Some(e) if kind == JobKind::Fits => {
                    failed.get_or_insert(e);
                }
                Some(e) => last_dropped = Some(e),
                None => {}
            }
            for k in 0..job.out.len() {
                out.push_scored(job.out.joints(k), job.out.pose(k), job.out.score(k));
            }
        }
        self.workers.jobs = jobs;
        match failed {
            Some(e) => Err(e),
            None => Ok(last_dropped),
        }
    }

    /// A helper's share: its inputs from the job, its results into it.
    fn run_job(&mut self, job: &mut Job) {
        self.config.clone_from(&job.config);
        let Some(intrinsics) = job.intrinsics else {
            job.error = Some(InitError::Worker);
            return;
        };
        let input = KeypointInput {
            pixels: &job.pixels,
            intrinsics: &intrinsics,
            camera_from_base: job.camera,
        };
        let all = 0..job.starts.len();
        let r = self.run_share(
            job.kind,
            job.slot,
            &job.starts,
            all,
            &input,
            &job.options,
            &mut job.out,
        );
        job.error = match r {
            Ok(dropped) => dropped,
            Err(e) => Some(e),
        };
    }

    /// Entries `range` of `starts` into `out`, on this thread.
    #[allow(clippy::too_many_arguments)]
    fn run_share(
        &mut self,
        kind: JobKind,
        slot: usize,
        starts: &StateList,
        range: std::ops::Range<usize>,
        input: &KeypointInput,
        options: &FitOptions,
        out: &mut StateList,
    ) -> Result<Option<InitError>, InitError> {
        let links = Arc::clone(&self.keypoint_links);
        let obs = KeypointObservation {
            keypoint_links: &links,
            pixels: input.pixels,
            intrinsics: input.intrinsics,
        };
        match kind {
            JobKind::Fits => {
                for k in range {
                    let (fp, rms) = fit_keypoints_in(
                        &mut self.fit_ws[slot],
                        &self.model,
                        &mut self.data,
                        &obs,
                        starts.joints(k),
                        &starts.pose(k),
                        options,
                    )?;
                    out.push_scored(self.fit_ws[slot].joints(), fp, rms);
                }
                Ok(None)
            }
            JobKind::Poses => Ok(self.pose_starts(starts, range, input, options, out)),
            JobKind::ClosedPoses => {
                for k in range {
                    match self.pose_for(starts.joints(k), input, Pnp::ClosedForm) {
                        Ok(p) => out.push_scored(starts.joints(k), p, 0.0),
                        Err(_) => {
                            out.push_scored(starts.joints(k), Isometry3::identity(), f64::NAN)
                        }
                    };
                }
                Ok(None)
            }
        }
    }
}
