//! Each tenant's share of the cores for ingest work (issue 9: one tenant's flood must not slow
//! another tenant's schedule reads beyond a bound).
//!
//! Parsing and applying a batch is CPU work. Without a share, a tenant with many writers keeps
//! every core busy and every other request waits for a time slice. With authentication on, a
//! tenant's ingest work (JSON bodies, NDJSON lines, Q snapshots) runs under at most
//! `limits.tenant_parallelism` permits at once (default: all cores but one, at least one), so a
//! core stays free for the runtime and the other tenants. Requests beyond the share wait for a
//! permit (asynchronously, still counted by the global concurrency limit); none is refused.
//! Without authentication there is one tenant and no share.

use std::collections::HashMap;
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The permits of every configured tenant.
#[derive(Default)]
pub struct TenantShares {
    shares: HashMap<String, Arc<Semaphore>>,
    permits: usize,
}

impl TenantShares {
    /// No share at all (authentication off).
    pub fn unlimited() -> TenantShares {
        TenantShares::default()
    }

    /// `permits` for each of `tenants`; 0 means all cores but one (at least one).
    pub fn new<'a>(tenants: impl IntoIterator<Item = &'a str>, permits: usize) -> TenantShares {
        let permits = if permits == 0 {
            default_parallelism()
        } else {
            permits
        };
        TenantShares {
            shares: tenants
                .into_iter()
                .map(|t| (t.to_owned(), Arc::new(Semaphore::new(permits))))
                .collect(),
            permits,
        }
    }

    /// Permits per tenant (0 when there is no share).
    pub fn permits(&self) -> usize {
        self.permits
    }

    /// Waits for one of `tenant`'s permits; `None` (at once) when the tenant has no share.
    pub async fn acquire(&self, tenant: &str) -> Option<OwnedSemaphorePermit> {
        let share = self.shares.get(tenant)?;
        // The semaphores are never closed, so acquiring cannot fail.
        share.clone().acquire_owned().await.ok()
    }
}

/// All cores but one, at least one.
fn default_parallelism() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get().saturating_sub(1).max(1))
        .unwrap_or(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_tenant_holds_at_most_its_permits_and_others_are_not_held_back() {
        let shares = TenantShares::new(["a", "b"], 2);
        let first = shares.acquire("a").await.expect("a share");
        let second = shares.acquire("a").await.expect("a share");
        // A third permit of a waits...
        let third = tokio::time::timeout(std::time::Duration::from_millis(50), shares.acquire("a"));
        assert!(third.await.is_err(), "a third permit was granted");
        // ...while b's are free.
        assert!(shares.acquire("b").await.is_some());
        drop(first);
        assert!(shares.acquire("a").await.is_some());
        drop(second);
    }

    #[tokio::test]
    async fn without_a_share_nothing_waits() {
        let shares = TenantShares::unlimited();
        assert!(shares.acquire("anyone").await.is_none());
        assert_eq!(shares.permits(), 0);
        let auto = TenantShares::new(["a"], 0);
        assert!(auto.permits() >= 1);
        assert!(TenantShares::new(["a"], 3)
            .acquire("unknown")
            .await
            .is_none());
    }
}
