//! Which part of a data set an item belongs to: fitted, or held out for evaluation.
//!
//! One type for both data sets the training side writes or reads (the Snake caption pictures
//! and RoboReward manifests), so `"train"` and `"test"` are spelt in one place.

use serde::{Deserialize, Serialize};

/// Which part of the data an item belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Used for fitting.
    Train,
    /// Held out for evaluation.
    Test,
}
