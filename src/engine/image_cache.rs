//! View images kept between the problems of a run (see [`ImageCache`]).

use std::collections::VecDeque;
use std::sync::Arc;

use ndarray::Array3;

/// Which resized image of a view an [`ImageCache`] entry holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) struct ImageKey {
    pub view: usize,
    pub width: u32,
    pub height: u32,
    pub pad: bool,
}

/// What an entry holds: whichever of the two forms is smaller.
#[derive(Debug)]
enum Held {
    /// The network input `[3, H, W]` and the decoded image's `(h0, w0)`.
    Resized(ImageKey, Array3<f32>, (usize, usize)),
    /// The decoded image `[h0, w0, 3]`, resized again at each use.
    Decoded(usize, Arc<Array3<u8>>),
}

impl Held {
    fn bytes(&self) -> usize {
        match self {
            Held::Resized(_, img, _) => img.len() * std::mem::size_of::<f32>(),
            Held::Decoded(_, rgb) => rgb.len(),
        }
    }
}

/// View images kept between [`crate::engine::Engine::problem_cached`] calls, least recently used
/// first out, up to a byte budget (0: keep nothing). Neighbouring reference views share most of
/// their source views, so a run over a scene decodes each image about once instead of once per
/// view that uses it. An entry holds the resized network input when that is smaller than the
/// decoded image (downscaled runs), else the decoded bytes (a quarter of the floats), whose
/// resize at each use costs a fraction of decoding.
#[derive(Debug, Default)]
pub struct ImageCache {
    budget: usize,
    bytes: usize,
    entries: VecDeque<Held>,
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

    /// Moves entry `pos` to the most recently used end and returns it.
    fn touch(&mut self, pos: usize) -> Option<&Held> {
        let entry = self.entries.remove(pos)?;
        self.entries.push_back(entry);
        self.entries.back()
    }

    /// The resized image `key` and its decoded size `(h0, w0)`, if held.
    pub(crate) fn resized(&mut self, key: &ImageKey) -> Option<(Array3<f32>, (usize, usize))> {
        let pos = self.entries.iter().position(|e| matches!(e, Held::Resized(k, _, _) if k == key))?;
        match self.touch(pos)? {
            Held::Resized(_, img, size) => Some((img.clone(), *size)),
            Held::Decoded(..) => None,
        }
    }

    /// The decoded image of `view`, if held.
    pub(crate) fn decoded(&mut self, view: usize) -> Option<Arc<Array3<u8>>> {
        let pos = self.entries.iter().position(|e| matches!(e, Held::Decoded(v, _) if *v == view))?;
        match self.touch(pos)? {
            Held::Decoded(_, rgb) => Some(rgb.clone()),
            Held::Resized(..) => None,
        }
    }

    /// Keeps view `key.view`'s image in the smaller of its two forms.
    pub(crate) fn insert(&mut self, key: ImageKey, img: &Array3<f32>, rgb: &Arc<Array3<u8>>) {
        let (h0, w0, _) = rgb.dim();
        let held = if img.len() * std::mem::size_of::<f32>() <= rgb.len() {
            Held::Resized(key, img.clone(), (h0, w0))
        } else {
            Held::Decoded(key.view, rgb.clone())
        };
        self.hold(key.view, held);
    }

    /// Holds `rgb` (`[H, W, 3]`, 8-bit RGB) as the decoded image of scene view `view`, replacing
    /// what was held for it; returns whether it fits the budget (else nothing is held for the view).
    /// [`crate::engine::Engine::problem_cached`] takes a held image instead of reading the view's
    /// `image_path`, so this is how views whose pixels are only in memory are estimated: hand
    /// each one's image to a cache whose budget holds them all (a problem only replaces an entry
    /// by a smaller form of the same view), then ask that cache for the problems.
    pub fn insert_decoded(&mut self, view: usize, rgb: Arc<Array3<u8>>) -> bool {
        self.hold(view, Held::Decoded(view, rgb))
    }

    /// Keeps `held` as the one entry of `view`, evicting the least recently used entries past the
    /// budget; `false` when it alone exceeds the budget (then the view has no entry).
    fn hold(&mut self, view: usize, held: Held) -> bool {
        // One form per view: a resized entry for another size is replaced too.
        self.entries.retain(|e| {
            let same = match e {
                Held::Resized(k, ..) => k.view == view,
                Held::Decoded(v, _) => *v == view,
            };
            if same {
                self.bytes -= e.bytes();
            }
            !same
        });
        let size = held.bytes();
        if size > self.budget {
            return false;
        }
        while self.bytes + size > self.budget {
            match self.entries.pop_front() {
                Some(old) => self.bytes -= old.bytes(),
                None => break,
            }
        }
        self.bytes += size;
        self.entries.push_back(held);
        true
    }
}
