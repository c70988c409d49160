//! A thread fed record batches through a short queue: a part file's writer (a merge's
//! [`crate::sink`]) and a row group's second encoder (the split encoder of [`crate::part`]) are
//! both one. The queue is bounded, so the sender never runs more than two batches ahead.

use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;

use arrow_array::RecordBatch;

use crate::error::{Result, StoreError};

/// Batches the sender may queue before it waits for the thread.
const QUEUE: usize = 2;

/// A thread that consumes the batches it is sent and returns a result once its queue closes.
/// Its error (or panic, as [`StoreError::Internal`]) comes back from [`BatchThread::send`] or
/// [`BatchThread::finish`]; a dropped one closes its queue and waits for the thread.
pub(crate) struct BatchThread<R> {
    /// What the thread does, for messages ("writing part file part-000001.parquet").
    what: String,
    batches: Option<SyncSender<RecordBatch>>,
    thread: Option<JoinHandle<Result<R>>>,
}

impl<R: Send + 'static> BatchThread<R> {
    /// Start `work` on a thread named `name`; it receives every batch sent until the queue is
    /// closed ([`BatchThread::close`], [`BatchThread::finish`]). `what` names the work in errors.
    pub(crate) fn spawn(
        name: &str,
        what: String,
        work: impl FnOnce(Receiver<RecordBatch>) -> Result<R> + Send + 'static,
    ) -> std::io::Result<Self> {
        let (batches, queue) = sync_channel::<RecordBatch>(QUEUE);
        let thread = std::thread::Builder::new()
            .name(name.to_string())
            .spawn(move || work(queue))?;
        Ok(Self {
            what,
            batches: Some(batches),
            thread: Some(thread),
        })
    }

    /// Queue `batch`. If the thread has stopped, its error (it failed on an earlier batch), or
    /// an error saying it stopped early.
    pub(crate) fn send(&mut self, batch: RecordBatch) -> Result<()> {
        match self.batches.as_ref().map(|b| b.send(batch)) {
            Some(Ok(())) => Ok(()),
            _ => match self.finish() {
                Err(e) => Err(e),
                // A thread that returned while its queue was open did not take this batch.
                Ok(_) => Err(StoreError::Internal {
                    what: format!("{} stopped before its last batch", self.what),
                }),
            },
        }
    }

    /// Close the queue: the thread ends after the batches already sent.
    pub(crate) fn close(&mut self) {
        self.batches = None;
    }

    /// Close the queue and wait for the thread: its result, or its error.
    pub(crate) fn finish(&mut self) -> Result<R> {
        self.close();
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(done)) => done,
            Some(Err(_)) => Err(StoreError::Internal {
                what: format!("{} panicked", self.what),
            }),
            None => Err(StoreError::Internal {
                what: format!("{} was already finished", self.what),
            }),
        }
    }
}

impl<R> Drop for BatchThread<R> {
    /// Abandoned (an error on the way): the thread ends once its queue closes, and is waited
    /// for, so whatever it holds (an open file) is released when this returns.
    fn drop(&mut self) {
        self.batches = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow_array::{ArrayRef, Int64Array};

    use super::*;

    fn batch(rows: i64) -> RecordBatch {
        let column: ArrayRef = Arc::new(Int64Array::from_iter_values(0..rows));
        RecordBatch::try_from_iter([("x", column)]).unwrap()
    }

    /// The rows of every batch sent, counted on the thread.
    fn counter() -> BatchThread<usize> {
        BatchThread::spawn("test-batches", "counting rows".into(), |queue| {
            Ok(queue.iter().map(|b| b.num_rows()).sum())
        })
        .unwrap()
    }

    #[test]
    fn the_thread_sees_every_batch_sent_before_finish() {
        let mut t = counter();
        for rows in [3, 0, 5, 7, 1] {
            t.send(batch(rows)).unwrap();
        }
        assert_eq!(t.finish().unwrap(), 16);
        let again = t.finish().unwrap_err().to_string();
        assert!(
            again.contains("counting rows was already finished"),
            "{again}"
        );
    }

    #[test]
    fn an_error_of_the_thread_comes_back_from_the_next_send() {
        let mut t: BatchThread<()> =
            BatchThread::spawn("test-batches", "failing".into(), |queue| {
                let first = queue.recv().map_err(|_| StoreError::Internal {
                    what: "no batch".into(),
                })?;
                Err(StoreError::Internal {
                    what: format!("refused a batch of {} rows", first.num_rows()),
                })
            })
            .unwrap();
        // The first send is taken; a later one finds the queue closed (the thread returned)
        // and reports the thread's own error.
        t.send(batch(4)).unwrap();
        let err = loop {
            if let Err(e) = t.send(batch(1)) {
                break e.to_string();
            }
        };
        assert!(err.contains("refused a batch of 4 rows"), "{err}");
    }

    #[test]
    fn a_thread_that_returns_early_is_an_error_not_a_lost_batch() {
        let mut t: BatchThread<u8> =
            BatchThread::spawn("test-batches", "an early return".into(), |_queue| Ok(7)).unwrap();
        let err = loop {
            if let Err(e) = t.send(batch(1)) {
                break e.to_string();
            }
        };
        assert!(
            err.contains("an early return stopped before its last batch"),
            "{err}"
        );
    }

    #[test]
    fn a_panic_is_an_internal_error_naming_the_work() {
        let mut t: BatchThread<()> = BatchThread::spawn(
            "test-batches",
            "encoding columns of x.parquet".into(),
            |q| {
                for b in q {
                    assert!(b.num_rows() < 2, "a deliberate panic");
                }
                Ok(())
            },
        )
        .unwrap();
        // Both are queued (the queue holds two); the second makes the thread panic.
        t.send(batch(1)).unwrap();
        t.send(batch(5)).unwrap();
        let err = t.finish().unwrap_err();
        assert!(matches!(err, StoreError::Internal { .. }), "{err}");
        let text = err.to_string();
        assert!(
            text.contains("encoding columns of x.parquet panicked"),
            "{text}"
        );
    }

    #[test]
    fn dropping_closes_the_queue_and_waits_for_the_thread() {
        let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let seen = done.clone();
        let mut t: BatchThread<()> =
            BatchThread::spawn("test-batches", "waiting".into(), move |q| {
                for _ in q {}
                std::thread::sleep(std::time::Duration::from_millis(20));
                seen.store(true, std::sync::atomic::Ordering::SeqCst);
                Ok(())
            })
            .unwrap();
        t.send(batch(2)).unwrap();
        drop(t);
        assert!(done.load(std::sync::atomic::Ordering::SeqCst));
    }
}
