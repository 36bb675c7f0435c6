//! The kernel contracts' and the CPU twins' internals that this crate's parity tests and
//! benches compare with the GPU's, public only with the `internals` feature (the tests and
//! benches enable it through the crate's dev-dependency on itself). Not part of the API.
//!
//! Its paths mirror the crate's own (`internals::cpu::track::solve` is `cpu::track::solve`), so
//! a test names an internal where it lives.

pub use crate::kernel::Backend;

/// The CPU twins.
pub mod cpu {
    pub use crate::cpu::{CpuBackend, CpuFrame};

    /// Farthest point sampling's twin.
    pub mod fps {
        pub use crate::cpu::fps::farthest_point_sampling;
    }

    /// Fusion's twin.
    pub mod fuse {
        pub use crate::cpu::fuse::near_discontinuity;
    }

    /// Tracking's twin.
    pub mod track {
        pub use crate::cpu::track::{instance_loss, keypoint_term, solve, TermMethod, TermScratch};
    }
}

/// The kernel contracts.
pub mod kernel {
    pub use crate::kernel::fps::FpsProblem;
    pub use crate::kernel::fuse::References;
    pub use crate::kernel::{FrameKey, RolloutKey};

    /// Farthest point sampling.
    pub mod fps {
        pub use crate::kernel::fps::min_pairwise_distance;
    }

    /// Grasp scoring.
    pub mod grasp {
        pub use crate::kernel::grasp::{template, LINE};
    }

    /// Pile rollouts.
    pub mod pile {
        pub use crate::kernel::pile::sample_cost;
    }

    /// The learned push model.
    pub mod push_net {
        pub use crate::kernel::push_net::{TENSORS, WEIGHT_COUNT};
    }

    /// Rollouts and their costs.
    pub mod rollout {
        pub use crate::kernel::rollout::{ensemble_cost, gyration, roll_out, sample_cost, task_cost};
    }
}
