//! The job queue: heavy work runs one job at a time on one worker thread, behind a queue of a
//! fixed depth. Queued and running jobs stay visible until they finish; the last finished ones
//! are kept for their results. A job whose inputs were dropped from the stores before it ran
//! is cancelled instead of run, as nobody could use its result.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex};

use serde_json::{json, Value};

use super::lock;
use crate::engine::Progress;

/// How a job ends when it does not produce a result.
pub(super) enum JobError {
    /// The job's inputs are gone: it was not run.
    Cancelled(String),
    /// The work failed.
    Failed(crate::Error),
    /// The job did not run to its end: the server shut down, or the work panicked.
    Aborted(&'static str),
}

impl From<crate::Error> for JobError {
    fn from(e: crate::Error) -> Self {
        Self::Failed(e)
    }
}

/// The work of a job: its result, or why there is none.
pub(super) type Work = Box<dyn FnOnce(&Progress) -> Result<Value, JobError> + Send>;

enum JobState {
    Queued,
    Running,
    Done(Value),
    Failed(String),
}

/// A job as the API shows it.
pub(super) struct Job {
    kind: &'static str,
    progress: Progress,
    state: Mutex<JobState>,
}

impl Job {
    /// `{job_id, kind, state, progress, stage, result, error}`.
    pub(super) fn to_json(&self, id: u64) -> Value {
        let (fraction, stage) = self.progress.get();
        let state = lock(&self.state);
        let (name, result, error) = match &*state {
            JobState::Queued => ("queued", Value::Null, Value::Null),
            JobState::Running => ("running", Value::Null, Value::Null),
            JobState::Done(v) => ("done", v.clone(), Value::Null),
            JobState::Failed(e) => ("failed", Value::Null, Value::String(e.clone())),
        };
        json!({ "job_id": id, "kind": self.kind, "state": name, "progress": fraction, "stage": stage, "result": result, "error": error })
    }

    fn finish(&self, outcome: Result<Value, JobError>) {
        let state = match outcome {
            Ok(value) => JobState::Done(value),
            Err(JobError::Failed(e)) => JobState::Failed(e.to_string()),
            Err(JobError::Aborted(why)) => JobState::Failed(why.to_string()),
            Err(JobError::Cancelled(why)) => {
                JobState::Failed(format!("cancelled before it ran: {why}"))
            }
        };
        self.progress.set(1.0, "finished");
        *lock(&self.state) = state;
    }
}

/// Why a job was not queued.
pub(super) enum Refused {
    /// The queue is full: try again later.
    Full { depth: usize },
    /// The server is stopping.
    Closed,
}

#[derive(Default)]
struct Queue {
    waiting: VecDeque<(u64, Work)>,
    jobs: HashMap<u64, Arc<Job>>,
    finished: VecDeque<u64>,
    closed: bool,
}

/// The bounded queue and the record of every job still visible.
pub(super) struct JobQueue {
    queue: Arc<(Mutex<Queue>, Condvar)>,
    depth: usize,
    finished_kept: usize,
}

impl JobQueue {
    pub(super) fn new(depth: usize, finished_kept: usize) -> Self {
        Self {
            queue: Arc::new((Mutex::new(Queue::default()), Condvar::new())),
            depth,
            finished_kept,
        }
    }

    /// Queues `work` as job `id`, unless `depth` jobs already wait.
    pub(super) fn submit(&self, id: u64, kind: &'static str, work: Work) -> Result<(), Refused> {
        let (queue, ready) = &*self.queue;
        let mut q = lock(queue);
        if q.closed {
            return Err(Refused::Closed);
        }
        if q.waiting.len() >= self.depth {
            return Err(Refused::Full { depth: self.depth });
        }
        let job = Arc::new(Job {
            kind,
            progress: Progress::new(),
            state: Mutex::new(JobState::Queued),
        });
        q.jobs.insert(id, job);
        q.waiting.push_back((id, work));
        ready.notify_one();
        Ok(())
    }

    /// Job `id`, if it is queued, running or among the last finished.
    pub(super) fn get(&self, id: u64) -> Option<Arc<Job>> {
        lock(&self.queue.0).jobs.get(&id).cloned()
    }

    /// Jobs waiting behind the running one.
    pub(super) fn waiting(&self) -> usize {
        lock(&self.queue.0).waiting.len()
    }

    /// Refuses new jobs, fails the queued ones and lets the worker end after the running one.
    pub(super) fn close(&self) {
        let (queue, ready) = &*self.queue;
        let mut q = lock(queue);
        q.closed = true;
        let waiting: Vec<u64> = q.waiting.drain(..).map(|(id, _)| id).collect();
        for id in waiting {
            if let Some(job) = q.jobs.get(&id) {
                job.finish(Err(JobError::Aborted("the server is shutting down")));
            }
        }
        ready.notify_all();
    }

    fn next(&self) -> Option<(Arc<Job>, Work)> {
        let (queue, ready) = &*self.queue;
        let mut q = lock(queue);
        loop {
            if q.closed {
                return None;
            }
            if let Some((id, work)) = q.waiting.pop_front() {
                let Some(job) = q.jobs.get(&id).cloned() else {
                    continue;
                };
                *lock(&job.state) = JobState::Running;
                return Some((job, work));
            }
            q = ready.wait(q).unwrap_or_else(|p| p.into_inner());
        }
    }

    fn retire(&self, job: &Arc<Job>) {
        let mut q = lock(&self.queue.0);
        let Some(id) = q
            .jobs
            .iter()
            .find(|(_, j)| Arc::ptr_eq(j, job))
            .map(|(id, _)| *id)
        else {
            return;
        };
        q.finished.push_back(id);
        while q.finished.len() > self.finished_kept.max(1) {
            if let Some(old) = q.finished.pop_front() {
                q.jobs.remove(&old);
            }
        }
    }
}

/// Starts the worker thread; it ends when the queue is closed.
pub(super) fn spawn_worker(jobs: &JobQueue) {
    let worker = JobQueue {
        queue: jobs.queue.clone(),
        depth: jobs.depth,
        finished_kept: jobs.finished_kept,
    };
    let spawned = std::thread::Builder::new()
        .name("spacer-jobs".into())
        .spawn(move || {
            while let Some((job, work)) = worker.next() {
                let outcome =
                    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(&job.progress)))
                        .unwrap_or_else(|_| {
                            Err(JobError::Aborted(
                                "internal error in the job; try again or report it",
                            ))
                        });
                job.finish(outcome);
                worker.retire(&job);
            }
        });
    if let Err(e) = spawned {
        tracing::error!("cannot start the job worker: {e}");
        jobs.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    fn wait_state(q: &JobQueue, id: u64, state: &str) -> Value {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let v = q.get(id).expect("job visible").to_json(id);
            if v["state"] == state {
                return v;
            }
            assert!(Instant::now() < deadline, "job {id} never {state}: {v}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    #[test]
    fn a_full_queue_refuses_and_queued_jobs_stay_visible() {
        let q = JobQueue::new(2, 4);
        spawn_worker(&q);
        let gate = Arc::new((Mutex::new(false), Condvar::new()));
        let g = gate.clone();
        let blocker: Work = Box::new(move |_| {
            let (m, cv) = &*g;
            let mut open = lock(m);
            while !*open {
                open = cv.wait(open).unwrap_or_else(|p| p.into_inner());
            }
            Ok(json!("first"))
        });
        assert!(q.submit(1, "test", blocker).is_ok());
        wait_state(&q, 1, "running");
        assert!(q.submit(2, "test", Box::new(|_| Ok(json!(2)))).is_ok());
        assert!(q
            .submit(
                3,
                "test",
                Box::new(|_| Err(JobError::Cancelled("gone".into())))
            )
            .is_ok());
        assert!(matches!(
            q.submit(4, "test", Box::new(|_| Ok(json!(4)))),
            Err(Refused::Full { depth: 2 })
        ));
        assert_eq!(q.get(2).expect("visible").to_json(2)["state"], "queued");
        {
            let (m, cv) = &*gate;
            *lock(m) = true;
            cv.notify_all();
        }
        assert_eq!(wait_state(&q, 1, "done")["result"], "first");
        assert_eq!(wait_state(&q, 2, "done")["result"], 2);
        let cancelled = wait_state(&q, 3, "failed");
        assert!(
            cancelled["error"]
                .as_str()
                .unwrap_or("")
                .contains("cancelled"),
            "{cancelled}"
        );
        q.close();
    }
}
