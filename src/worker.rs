//! A localizer on its own thread, for callers that must not block: submit
//! windows, get a [`Pending`] handle back at once, then poll it or wait on
//! it with a timeout. The real-time monitor runs GPU localization this way.

use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::core::window::WINDOW_VALUES;
use crate::error::{Error, Result};
use crate::localizer::{Localizer, Scored};

struct Job {
    windows: Vec<f32>,
    reply: mpsc::SyncSender<Completed>,
}

/// What a submission came back with.
#[derive(Debug)]
pub struct Completed {
    /// One answer per submitted window, or the backend's error (a GPU
    /// timeout or lost device among them).
    pub answers: Result<Vec<Scored>>,
    /// The submitted values, handed back so that their buffer can be reused.
    pub windows: Vec<f32>,
    /// When the localizer's thread started and finished this submission.
    pub started_at: Instant,
    /// When the localizer's thread finished it.
    pub finished_at: Instant,
}

/// A [`Localizer`] serving submissions on a thread of its own, one at a time
/// in submission order. Dropping it lets the submissions already made
/// finish, then stops the thread.
///
/// ```
/// use std::sync::Arc;
/// use std::time::Duration;
/// use rlcnn::core::model::Architecture;
/// use rlcnn::core::weights::{InitOptions, ModelWeights};
/// use rlcnn::worker::LocalizerThread;
/// use rlcnn::Localizer;
/// let weights = Arc::new(ModelWeights::random(Architecture::RlCnn, InitOptions { seed: 3, randomize_statistics: false }));
/// let thread = LocalizerThread::spawn(Arc::new(Localizer::cpu(weights)?))?;
/// let mut pending = thread.submit(vec![0.5; 2 * 2400])?; // two windows
/// // ... the caller's loop goes on; `pending.poll()` does not block ...
/// let done = pending.wait(Duration::from_secs(10))?;
/// assert_eq!(done.answers?.len(), 2);
/// # Ok::<(), rlcnn::Error>(())
/// ```
pub struct LocalizerThread {
    localizer: Arc<Localizer>,
    jobs: Option<mpsc::Sender<Job>>,
    thread: Option<JoinHandle<()>>,
}

impl LocalizerThread {
    /// Starts the thread (named `rlcnn-localizer`).
    pub fn spawn(localizer: Arc<Localizer>) -> Result<Self> {
        let (jobs, queue) = mpsc::channel::<Job>();
        let served = localizer.clone();
        let thread = std::thread::Builder::new()
            .name("rlcnn-localizer".into())
            .spawn(move || {
                for job in queue {
                    let started_at = Instant::now();
                    let mut answers: Vec<Scored> = (0..job.windows.len() / WINDOW_VALUES)
                        .map(|_| Err(crate::Rejection::NonFinite { sample: 0, axis: 0 }))
                        .collect();
                    let result = served
                        .localize_into(&job.windows, &mut answers)
                        .map(|()| answers);
                    // A dropped handle no longer wants the answer.
                    let _ = job.reply.send(Completed {
                        answers: result,
                        windows: job.windows,
                        started_at,
                        finished_at: Instant::now(),
                    });
                }
            })
            .map_err(|e| Error::Worker(format!("cannot start the thread: {e}")))?;
        Ok(LocalizerThread {
            localizer,
            jobs: Some(jobs),
            thread: Some(thread),
        })
    }

    /// The localizer it runs.
    pub fn localizer(&self) -> &Arc<Localizer> {
        &self.localizer
    }

    /// Queues the windows whose recorded values lie back to back in
    /// `windows` (a whole number of 2 400-value windows) and returns at once.
    pub fn submit(&self, windows: Vec<f32>) -> Result<Pending> {
        if !windows.len().is_multiple_of(WINDOW_VALUES) {
            return Err(Error::InvalidArgument(format!(
                "submit: {} values are not a whole number of {WINDOW_VALUES}-value windows",
                windows.len()
            )));
        }
        let count = windows.len() / WINDOW_VALUES;
        let (reply, answer) = mpsc::sync_channel(1);
        self.jobs
            .as_ref()
            .expect("sender lives until drop")
            .send(Job { windows, reply })
            .map_err(|_| Error::Worker("the thread has stopped (it panicked)".into()))?;
        Ok(Pending {
            answer,
            windows: count,
            taken: false,
        })
    }
}

impl Drop for LocalizerThread {
    fn drop(&mut self) {
        drop(self.jobs.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// A submission in flight: [`Pending::poll`] never blocks,
/// [`Pending::wait`] blocks at most its timeout.
#[derive(Debug)]
pub struct Pending {
    answer: mpsc::Receiver<Completed>,
    windows: usize,
    taken: bool,
}

impl Pending {
    /// How many windows were submitted.
    pub fn windows(&self) -> usize {
        self.windows
    }

    /// The result if it is ready (`None`: still running), without blocking.
    pub fn poll(&mut self) -> Option<Result<Completed>> {
        if self.taken {
            return Some(Err(Error::Worker("this result was already taken".into())));
        }
        match self.answer.try_recv() {
            Ok(done) => {
                self.taken = true;
                Some(Ok(done))
            }
            Err(mpsc::TryRecvError::Empty) => None,
            Err(mpsc::TryRecvError::Disconnected) => {
                self.taken = true;
                Some(Err(Error::Worker(
                    "the thread stopped before answering (it panicked)".into(),
                )))
            }
        }
    }

    /// Waits up to `timeout` for the result; past it, [`Error::NotReady`]
    /// (the work goes on: wait or poll again).
    pub fn wait(&mut self, timeout: Duration) -> Result<Completed> {
        if self.taken {
            return Err(Error::Worker("this result was already taken".into()));
        }
        match self.answer.recv_timeout(timeout) {
            Ok(done) => {
                self.taken = true;
                Ok(done)
            }
            Err(mpsc::RecvTimeoutError::Timeout) => Err(Error::NotReady {
                what: format!("the localization of {} window(s)", self.windows),
                seconds: timeout.as_secs_f64(),
            }),
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                self.taken = true;
                Err(Error::Worker(
                    "the thread stopped before answering (it panicked)".into(),
                ))
            }
        }
    }
}
