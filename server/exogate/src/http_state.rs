//! What every HTTP handler shares (the axum state) and the server's serving state. A leaf: the
//! router (`crate::http`), the admin routes (`crate::admin`) and the dashboard
//! (`crate::dashboard`) all take it, and it imports none of them.

use std::sync::Arc;

use exogate_core::metrics::Metrics;
use exogate_core::registry::Registry;

use crate::auth::AdminAuth;
use crate::telemetry::Feed;

/// The HTTP port's state.
#[derive(Debug, Clone)]
pub struct HttpState {
    pub registry: Arc<Registry>,
    pub metrics: Metrics,
    /// The dashboard's data (`crate::dashboard`).
    pub feed: Feed,
    pub admin: AdminAuth,
    /// Slots for dashboard event streams (`--max-sse-clients`).
    pub sse_slots: Arc<tokio::sync::Semaphore>,
    /// Whether the server is draining (then `/ready` is 503).
    pub serving: Arc<ServingState>,
    /// The controller's phase model and torque profiles (`/v1/profiles`).
    pub controllers: Arc<exogate_core::controllers::Controllers>,
}

/// What `/ready` and the gRPC health service report, beside the registry.
#[derive(Debug, Default)]
pub struct ServingState {
    draining: std::sync::atomic::AtomicBool,
}

impl ServingState {
    pub fn start_draining(&self) {
        self.draining
            .store(true, std::sync::atomic::Ordering::Release);
    }

    pub fn draining(&self) -> bool {
        self.draining.load(std::sync::atomic::Ordering::Acquire)
    }

    /// `Ok` when the server should take traffic, or why not.
    pub fn check(&self, registry: &Registry) -> Result<(), String> {
        if self.draining() {
            return Err("draining: the server is shutting down".into());
        }
        let snapshot = registry.snapshot();
        if snapshot.is_empty() {
            return Err("no model loaded".into());
        }
        let sick = snapshot.unhealthy();
        if !sick.is_empty() {
            return Err(format!(
                "inference keeps failing (panics or backend errors) for {}",
                sick.join(", ")
            ));
        }
        Ok(())
    }
}
