//! One writer per map across a fleet: a lease held in the map's own directory.
//!
//! Why a file and not a Kubernetes Lease: what the lease protects is the map directory on a
//! shared volume, and every process that can write the map can reach that volume, while not
//! every one can reach the API server (a `posegnn-map add` on a workstation, a server outside a
//! cluster). `flock` is not used: network file systems honour it unreliably. The lease file is
//! created with `O_EXCL` (atomic on local file systems and on NFSv3+), holds its holder's name
//! and an expiry that the holder renews, and is removed when the holder is done.
//!
//! Failure model: a holder that dies (SIGKILL, a lost node) leaves the file; it stops being
//! valid at its expiry (the lease length after its last renewal) and the next writer takes it
//! over. Expiry is read against the taker's clock, so clocks across nodes must agree to well
//! within the lease length (NTP does). A holder paused longer than its lease (a frozen VM) can
//! find its lease taken; it checks before it commits and gives up then, but a commit already
//! under way when the pause began is not fenced. Two contenders taking over the same expired
//! lease at the same instant are told apart by the rename: only one moves the expired file
//! away, and the other finds the new holder's file.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

/// The lease file in a map directory.
pub const LEASE_FILE: &str = ".writer.lease";

/// Why a lease was not obtained or is no longer held.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LeaseError {
    /// Another writer holds the map.
    #[error("map is being changed by {holder} (lease valid for {remaining_s:.1} s more)")]
    Held {
        /// Who holds it.
        holder: String,
        /// Seconds until it expires unless renewed.
        remaining_s: f64,
    },
    /// The lease was taken over (ours expired) or removed.
    #[error("the writer lease on {0} was lost before the commit")]
    Lost(PathBuf),
    /// The file system refused.
    #[error("lease file {path}: {message}")]
    Io {
        /// The lease file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Record {
    holder: String,
    /// A token unique to this holding, so a holder recognises its own file.
    token: String,
    expires_unix_ms: u64,
}

/// A held lease; released when dropped.
#[derive(Debug)]
pub struct WriterLease {
    path: PathBuf,
    record: Record,
    ttl: Duration,
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> LeaseError + '_ {
    move |e| LeaseError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn read(path: &Path) -> Option<Record> {
    std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
}

impl WriterLease {
    /// Takes the lease on the map in `dir` for `ttl` as `holder`, or says who holds it.
    pub fn acquire(dir: &Path, holder: &str, ttl: Duration) -> Result<WriterLease, LeaseError> {
        let path = dir.join(LEASE_FILE);
        let record = Record {
            holder: holder.to_string(),
            token: format!(
                "{}-{}-{}",
                std::process::id(),
                now_ms(),
                rand::random::<u64>()
            ),
            expires_unix_ms: now_ms() + ttl.as_millis() as u64,
        };
        for _ in 0..3 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    let bytes = serde_json::to_vec(&record).unwrap_or_default();
                    f.write_all(&bytes).map_err(io_err(&path))?;
                    f.sync_all().map_err(io_err(&path))?;
                    return Ok(WriterLease { path, record, ttl });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(io_err(&path)(e)),
            }
            let Some(current) = read(&path) else {
                // Being written this instant, or garbage: a file older than the lease length
                // is garbage.
                let old = std::fs::metadata(&path)
                    .and_then(|m| m.modified())
                    .ok()
                    .and_then(|m| m.elapsed().ok())
                    .is_some_and(|age| age > ttl);
                if old {
                    let _ = std::fs::remove_file(&path);
                    continue;
                }
                return Err(LeaseError::Held {
                    holder: "an unknown writer (the lease file is being written)".into(),
                    remaining_s: ttl.as_secs_f64(),
                });
            };
            let now = now_ms();
            if current.expires_unix_ms > now {
                return Err(LeaseError::Held {
                    holder: current.holder,
                    remaining_s: (current.expires_unix_ms - now) as f64 / 1e3,
                });
            }
            // Expired: move it aside; only one contender's rename of this file succeeds, and
            // it checks that what it moved is the expired record, not a new holder's.
            let aside = dir.join(format!("{LEASE_FILE}.expired-{}", record.token));
            if std::fs::rename(&path, &aside).is_ok() {
                let moved = read(&aside);
                if moved.as_ref() != Some(&current) {
                    // A new holder's file: put it back unless yet another one appeared.
                    let _ = std::fs::hard_link(&aside, &path);
                }
                let _ = std::fs::remove_file(&aside);
            }
        }
        match read(&path) {
            Some(r) => Err(LeaseError::Held {
                remaining_s: r.expires_unix_ms.saturating_sub(now_ms()) as f64 / 1e3,
                holder: r.holder,
            }),
            None => Err(LeaseError::Held {
                holder: "another writer".into(),
                remaining_s: ttl.as_secs_f64(),
            }),
        }
    }

    /// Whether the file still names this holding and has not expired.
    pub fn check(&self) -> Result<(), LeaseError> {
        match read(&self.path) {
            Some(r) if r.token == self.record.token && r.expires_unix_ms > now_ms() => Ok(()),
            _ => Err(LeaseError::Lost(self.path.clone())),
        }
    }

    /// Extends the lease by its length from now (written beside, then renamed over, so a
    /// reader never sees half a record).
    pub fn renew(&mut self) -> Result<(), LeaseError> {
        self.check()?;
        let mut record = self.record.clone();
        record.expires_unix_ms = now_ms() + self.ttl.as_millis() as u64;
        let tmp = self
            .path
            .with_file_name(format!("{LEASE_FILE}.renew-{}", record.token));
        let bytes = serde_json::to_vec(&record).unwrap_or_default();
        std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &self.path).map_err(io_err(&self.path))?;
        self.record = record;
        Ok(())
    }

    /// The lease's length.
    pub fn ttl(&self) -> Duration {
        self.ttl
    }
}

impl Drop for WriterLease {
    fn drop(&mut self) {
        if self.check().is_ok() {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// A lease renewed every third of its length on a thread beside until it is dropped (then
/// released).
pub struct RenewedLease {
    lease: std::sync::Arc<std::sync::Mutex<WriterLease>>,
    stop: Option<std::sync::mpsc::Sender<()>>,
    renewer: Option<std::thread::JoinHandle<()>>,
    dir: PathBuf,
}

impl RenewedLease {
    /// Takes the lease on `dir` (see [`WriterLease::acquire`]) and starts renewing it.
    pub fn acquire(dir: &Path, holder: &str, ttl: Duration) -> Result<RenewedLease, LeaseError> {
        let lease = std::sync::Arc::new(std::sync::Mutex::new(WriterLease::acquire(
            dir, holder, ttl,
        )?));
        let (stop, stop_rx) = std::sync::mpsc::channel::<()>();
        let renewer = {
            let lease = lease.clone();
            std::thread::spawn(move || {
                while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                    stop_rx.recv_timeout(ttl / 3)
                {
                    if let Ok(mut l) = lease.lock()
                        && l.renew().is_err()
                    {
                        return;
                    }
                }
            })
        };
        Ok(RenewedLease {
            lease,
            stop: Some(stop),
            renewer: Some(renewer),
            dir: dir.to_path_buf(),
        })
    }

    /// Whether it is still held (call it right before the commit).
    pub fn check(&self) -> Result<(), LeaseError> {
        self.lease
            .lock()
            .map_err(|_| LeaseError::Lost(self.dir.join(LEASE_FILE)))?
            .check()
    }
}

impl Drop for RenewedLease {
    fn drop(&mut self) {
        drop(self.stop.take());
        if let Some(t) = self.renewer.take() {
            let _ = t.join();
        }
        // The WriterLease is released when its last handle, this one, drops.
    }
}

/// Runs `work` and then `commit` (what makes the change visible) holding the lease on `dir`,
/// renewed until both are done (writing a large map's tensors can take longer than the lease),
/// and checks it is still held before the commit.
pub fn with_lease<T, R, E: From<LeaseError>>(
    dir: &Path,
    holder: &str,
    ttl: Duration,
    work: impl FnOnce() -> Result<T, E>,
    commit: impl FnOnce(T) -> Result<R, E>,
) -> Result<R, E> {
    let lease = RenewedLease::acquire(dir, holder, ttl)?;
    let value = work()?;
    lease.check()?;
    commit(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh directory, removed again when the test ends (passed or not).
    struct Dir(PathBuf);

    impl std::ops::Deref for Dir {
        type Target = Path;
        fn deref(&self) -> &Path {
            &self.0
        }
    }

    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn dir(name: &str) -> Dir {
        let d = std::env::temp_dir().join(format!("posegnn-lease-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }

    #[test]
    fn a_second_writer_is_refused_with_the_holders_name() {
        let d = dir("second");
        let first = WriterLease::acquire(&d, "pod-a", Duration::from_secs(30)).unwrap();
        match WriterLease::acquire(&d, "pod-b", Duration::from_secs(30)) {
            Err(LeaseError::Held {
                holder,
                remaining_s,
            }) => {
                assert_eq!(holder, "pod-a");
                assert!(remaining_s > 25.0);
            }
            other => panic!("{other:?}"),
        }
        drop(first);
        let again = WriterLease::acquire(&d, "pod-b", Duration::from_secs(30)).unwrap();
        again.check().unwrap();
    }

    #[test]
    fn an_expired_lease_is_taken_over_and_its_holder_knows() {
        let d = dir("expired");
        let mut dead = WriterLease::acquire(&d, "pod-a", Duration::from_millis(50)).unwrap();
        std::thread::sleep(Duration::from_millis(80));
        let taker = WriterLease::acquire(&d, "pod-b", Duration::from_secs(30)).unwrap();
        assert!(matches!(dead.check(), Err(LeaseError::Lost(_))));
        assert!(dead.renew().is_err());
        drop(dead);
        // The old holder's drop did not remove the new holder's file.
        taker.check().unwrap();
    }

    #[test]
    fn renewal_keeps_a_lease_past_its_first_length() {
        let d = dir("renew");
        // Renewed four times, 1.2 s past a 1 s lease; each renewal has 0.7 s to spare, since a
        // loaded 2-vCPU CI host stalled a 100 ms sleep past a 200 ms lease (2026-12-25).
        let mut l = WriterLease::acquire(&d, "pod-a", Duration::from_millis(1000)).unwrap();
        for _ in 0..4 {
            std::thread::sleep(Duration::from_millis(300));
            l.renew().unwrap();
        }
        assert!(matches!(
            WriterLease::acquire(&d, "pod-b", Duration::from_secs(1)),
            Err(LeaseError::Held { .. })
        ));
    }

    #[test]
    fn with_lease_renews_during_long_work_and_commits() {
        let d = dir("with");
        let committed = std::cell::Cell::new(false);
        with_lease::<_, _, LeaseError>(
            &d,
            "pod-a",
            // Work of more than twice the lease; the renewals (every 300 ms) have 600 ms to
            // spare on a loaded host.
            Duration::from_millis(900),
            || {
                std::thread::sleep(Duration::from_millis(2000));
                Ok(7)
            },
            |v| {
                assert_eq!(v, 7);
                committed.set(true);
                Ok(())
            },
        )
        .unwrap();
        assert!(committed.get());
        assert!(!d.join(LEASE_FILE).exists(), "released");
    }
}
