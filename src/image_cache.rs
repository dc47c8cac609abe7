//! Resized view images kept between the problems of a run (see [`ImageCache`]).

use ndarray::Array3;

use crate::camera::Camera;

/// Which resized image of a view an [`ImageCache`] entry holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) struct ImageKey {
    pub view: usize,
    pub width: u32,
    pub height: u32,
    pub pad: bool,
}

/// Resized view images kept between [`crate::engine::Engine::problem_cached`] calls, least recently used first
/// out, up to a byte budget (0: keep nothing). Neighbouring reference views share most of their
/// source views, so a run over a scene decodes each image about once instead of once per view
/// that uses it.
#[derive(Debug, Default)]
pub struct ImageCache {
    budget: usize,
    bytes: usize,
    entries: std::collections::VecDeque<(ImageKey, Array3<f32>, Camera)>,
}

impl ImageCache {
    /// A cache holding at most `budget_bytes` of images.
    pub fn new(budget_bytes: usize) -> Self {
        Self { budget: budget_bytes, ..Self::default() }
    }

    /// Bytes of images held.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    pub(crate) fn contains(&self, key: &ImageKey) -> bool {
        self.entries.iter().any(|(k, _, _)| k == key)
    }

    pub(crate) fn get(&mut self, key: &ImageKey) -> Option<(Array3<f32>, Camera)> {
        let pos = self.entries.iter().position(|(k, _, _)| k == key)?;
        let entry = self.entries.remove(pos)?;
        let out = (entry.1.clone(), entry.2.clone());
        self.entries.push_back(entry);
        Some(out)
    }

    pub(crate) fn insert(&mut self, key: ImageKey, (img, cam): &(Array3<f32>, Camera)) {
        let size = img.len() * std::mem::size_of::<f32>();
        if size > self.budget {
            return;
        }
        while self.bytes + size > self.budget {
            match self.entries.pop_front() {
                Some((_, old, _)) => self.bytes -= old.len() * std::mem::size_of::<f32>(),
                None => break,
            }
        }
        self.bytes += size;
        self.entries.push_back((key, img.clone(), cam.clone()));
    }
}
