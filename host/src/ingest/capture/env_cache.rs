//! Environment images shared between frames ([`EnvCache`]).

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::image::RgbImage;

use super::checks::check_equirectangular;
use super::load::{Refusal, read_checked};

/// Environment images an [`EnvCache`] keeps by default.
const ENV_CACHE_DEFAULT_LEN: usize = 4;

/// Recently loaded environment images by path (including failures, so a bad
/// capture-wide environment is read once, not once per frame).
pub struct EnvCache {
    capacity: usize,
    /// Least recently used first.
    entries: Vec<(PathBuf, Result<Arc<RgbImage>, Refusal>)>,
}

impl Default for EnvCache {
    fn default() -> Self {
        Self::with_capacity(ENV_CACHE_DEFAULT_LEN)
    }
}

impl fmt::Debug for EnvCache {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EnvCache")
            .field("capacity", &self.capacity)
            .field(
                "paths",
                &self.entries.iter().map(|(p, _)| p).collect::<Vec<_>>(),
            )
            .finish()
    }
}

impl EnvCache {
    /// A cache keeping at most `capacity` (at least 1) images.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            entries: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn clear(&mut self) {
        self.entries.clear();
    }

    pub(super) fn get_or_load(&mut self, path: &Path) -> Result<Arc<RgbImage>, Refusal> {
        if let Some(pos) = self.entries.iter().position(|(p, _)| p == path) {
            let entry = self.entries.remove(pos);
            let result = entry.1.clone();
            self.entries.push(entry);
            return result;
        }
        let result = read_checked(path, check_equirectangular).map(Arc::new);
        if self.entries.len() >= self.capacity {
            drop(self.entries.remove(0));
        }
        self.entries.push((path.to_owned(), result.clone()));
        result
    }
}
