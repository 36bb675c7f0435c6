//! The views of one time step as host data: per camera a depth image, and optionally a colour
//! image, a descriptor map and an instance label image. A [`Frame`] is validated once when it is
//! built, so backends can rely on consistent sizes and channel counts.
//!
//! **May import:** `camera` only (host data, the bottom of the crate).

use crate::camera::Camera;

/// Why a set of views does not form a frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// No views at all.
    #[error("a frame needs at least one view")]
    NoViews,
    /// An image's size differs from the camera's.
    #[error("view {view}: {what} is {found_w}×{found_h} but the depth image is {width}×{height}")]
    SizeMismatch {
        /// View index.
        view: usize,
        /// Which image.
        what: &'static str,
        /// Expected width.
        width: u32,
        /// Expected height.
        height: u32,
        /// Found width.
        found_w: u32,
        /// Found height.
        found_h: u32,
    },
    /// A map's data length does not match its shape.
    #[error("view {view}: {what} holds {found} values, its shape needs {expected}")]
    BadLength {
        /// View index.
        view: usize,
        /// Which map.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Actual length.
        found: usize,
    },
    /// Descriptor maps of different widths.
    #[error("view {view} has {found} descriptor channels but view 0 has {expected}: all views need the same descriptor width")]
    FeatureWidthMismatch {
        /// View index.
        view: usize,
        /// Channels of view 0.
        expected: usize,
        /// Channels of this view.
        found: usize,
    },
    /// Some views have an optional layer and others do not.
    #[error("view {view} {has} {what} but view 0 {has_not}: either every view has it or none")]
    MissingLayer {
        /// View index.
        view: usize,
        /// Which layer.
        what: &'static str,
        /// "has" / "lacks" for this view.
        has: &'static str,
        /// The opposite word for view 0.
        has_not: &'static str,
    },
    /// A map with zero cells or zero channels, or larger than its image.
    #[error("view {view}: {what} of {width}×{height}×{channels} is unusable (empty, or larger than the image)")]
    BadMap {
        /// View index.
        view: usize,
        /// Which map.
        what: &'static str,
        /// Map width.
        width: u32,
        /// Map height.
        height: u32,
        /// Channels.
        channels: usize,
    },
    /// Non-finite values in an attribute map.
    #[error("view {view}: {what} has a non-finite value at element {index}")]
    NonFinite {
        /// View index.
        view: usize,
        /// Which map.
        what: &'static str,
        /// Flat element index.
        index: usize,
    },
}

/// A buffer of host data shared, not copied, by whoever holds it: a frame, its clones and the
/// CPU backend's copy of it all point at one allocation (an upload to the CPU backend copies
/// no image). Reads go through `Deref` to a slice; a write copies the buffer first when it is
/// shared (`DerefMut` is copy-on-write), so holders never see each other's edits.
#[derive(Clone, PartialEq, Default)]
pub struct Shared<T>(std::sync::Arc<Vec<T>>);

impl<T> Shared<T> {
    /// Whether two handles share one allocation.
    pub fn ptr_eq(a: &Self, b: &Self) -> bool {
        std::sync::Arc::ptr_eq(&a.0, &b.0)
    }

    /// The values as a `Vec`: moved out when this is the only handle, copied otherwise.
    pub fn into_vec(self) -> Vec<T>
    where
        T: Clone,
    {
        std::sync::Arc::try_unwrap(self.0).unwrap_or_else(|shared| (*shared).clone())
    }
}

impl<T> From<Vec<T>> for Shared<T> {
    fn from(v: Vec<T>) -> Self {
        Self(std::sync::Arc::new(v))
    }
}

impl<T: PartialEq> PartialEq<Vec<T>> for Shared<T> {
    fn eq(&self, other: &Vec<T>) -> bool {
        self.0.as_slice() == other.as_slice()
    }
}

impl<T> FromIterator<T> for Shared<T> {
    fn from_iter<I: IntoIterator<Item = T>>(iter: I) -> Self {
        Self::from(iter.into_iter().collect::<Vec<T>>())
    }
}

impl<T> std::ops::Deref for Shared<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.0
    }
}

impl<T: Clone> std::ops::DerefMut for Shared<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        std::sync::Arc::<Vec<T>>::make_mut(&mut self.0).as_mut_slice()
    }
}

impl<T: std::fmt::Debug> std::fmt::Debug for Shared<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Shared({} values)", self.0.len())
    }
}

/// A depth image in metres; 0 means no reading.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major depths.
    pub data: Shared<f32>,
}

impl DepthImage {
    /// A depth image; non-finite and negative values become 0 (no reading, SPEC §1).
    pub fn new(width: u32, height: u32, mut data: Vec<f32>) -> Self {
        for d in &mut data {
            if !(d.is_finite() && *d > 0.0) {
                *d = 0.0;
            }
        }
        Self { width, height, data: data.into() }
    }

    /// The depth at integer pixel (u, v), 0 outside.
    pub fn at(&self, u: i64, v: i64) -> f32 {
        if u < 0 || v < 0 || u >= self.width as i64 || v >= self.height as i64 {
            return 0.0;
        }
        self.data[v as usize * self.width as usize + u as usize]
    }
}

/// A dense attribute map of `height × width × channels` (row-major, channels innermost), such as
/// a descriptor map or a colour image scaled to [0, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct AttributeMap {
    /// Cells per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Channels per cell.
    pub channels: usize,
    /// Values, `(row · width + column) · channels + channel`.
    pub data: Shared<f32>,
}

impl AttributeMap {
    /// A map of `width × height` cells of `channels` values (checked when a frame is built).
    pub fn new(width: u32, height: u32, channels: usize, data: Vec<f32>) -> Self {
        Self { width, height, channels, data: data.into() }
    }

    /// The channels of cell (x, y).
    pub fn cell(&self, x: usize, y: usize) -> &[f32] {
        let i = (y * self.width as usize + x) * self.channels;
        &self.data[i..i + self.channels]
    }

    fn check(&self, view: usize, what: &'static str, image: (u32, u32)) -> Result<(), FrameError> {
        let expected = self.width as usize * self.height as usize * self.channels;
        if self.data.len() != expected {
            return Err(FrameError::BadLength { view, what, expected, found: self.data.len() });
        }
        if expected == 0 || self.width > image.0 || self.height > image.1 {
            return Err(FrameError::BadMap {
                view,
                what,
                width: self.width,
                height: self.height,
                channels: self.channels,
            });
        }
        if let Some(index) = self.data.iter().position(|v| !v.is_finite()) {
            return Err(FrameError::NonFinite { view, what, index });
        }
        Ok(())
    }
}

/// One detected instance in a view's mask.
#[derive(Debug, Clone, PartialEq)]
pub struct MaskInstance {
    /// Its id in the label image (1..=255).
    pub id: u8,
    /// Its text label.
    pub label: String,
    /// Detector confidence in [0, 1].
    pub confidence: f32,
}

/// A view's instance label image (0 = background) with its instances.
#[derive(Debug, Clone, PartialEq)]
pub struct InstanceMask {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Row-major labels.
    pub labels: Vec<u8>,
    /// The instances the labels refer to.
    pub instances: Vec<MaskInstance>,
}

/// Why an instance mask disagrees with its instance list.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MaskError {
    /// A label image uses an id its instance list lacks.
    #[error("the mask image uses id {id}, which its instance list does not name")]
    UnlistedId {
        /// The id.
        id: u8,
    },
    /// An instance list names an id the image never uses.
    #[error("instance {id} is listed but no pixel of the mask image has it")]
    UnusedId {
        /// The id.
        id: u8,
    },
    /// A confidence outside [0, 1].
    #[error("instance {id} has confidence {confidence}, outside [0, 1]")]
    BadConfidence {
        /// The id.
        id: u8,
        /// The value.
        confidence: f32,
    },
}

impl InstanceMask {
    /// Checks the labels against the instance list: every id used is listed, every listed id
    /// is used, confidences in [0, 1].
    pub fn check(&self) -> Result<(), MaskError> {
        let mut used = [false; 256];
        for &l in &self.labels {
            used[l as usize] = true;
        }
        for inst in &self.instances {
            if !(0.0..=1.0).contains(&inst.confidence) {
                return Err(MaskError::BadConfidence { id: inst.id, confidence: inst.confidence });
            }
            if !used[inst.id as usize] {
                return Err(MaskError::UnusedId { id: inst.id });
            }
        }
        for id in 1..=255u8 {
            if used[id as usize] && !self.instances.iter().any(|i| i.id == id) {
                return Err(MaskError::UnlistedId { id });
            }
        }
        Ok(())
    }

    /// The one-hot map of the labels with `channels` channels (channel 0 is background); labels
    /// at or above `channels` count as background.
    pub fn one_hot(&self, channels: usize) -> AttributeMap {
        let mut data = vec![0.0f32; self.labels.len() * channels];
        for (cell, &l) in self.labels.iter().enumerate() {
            let c = if (l as usize) < channels { l as usize } else { 0 };
            data[cell * channels + c] = 1.0;
        }
        AttributeMap::new(self.width, self.height, channels, data)
    }
}

/// One camera's observation at one time step.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// The camera.
    pub camera: Camera,
    /// Depth in metres, the camera's image size.
    pub depth: DepthImage,
    /// RGB in [0, 1], full image size, 3 channels.
    pub color: Option<AttributeMap>,
    /// Descriptor map, usually much smaller than the image.
    pub features: Option<AttributeMap>,
    /// Instance labels, full image size.
    pub mask: Option<InstanceMask>,
}

/// All views at one time step, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    views: Vec<View>,
}

impl Frame {
    /// Validates the views: at least one; images the size of their camera; colour with 3
    /// channels; every optional layer in all views or none; one descriptor width.
    pub fn new(views: Vec<View>) -> Result<Self, FrameError> {
        let first = views.first().ok_or(FrameError::NoViews)?;
        let layers = (first.color.is_some(), first.features.is_some(), first.mask.is_some());
        let width0 = first.features.as_ref().map(|f| f.channels);
        for (i, v) in views.iter().enumerate() {
            let size = (v.camera.width(), v.camera.height());
            let mismatch = |what, w, h| FrameError::SizeMismatch {
                view: i,
                what,
                width: size.0,
                height: size.1,
                found_w: w,
                found_h: h,
            };
            if (v.depth.width, v.depth.height) != size {
                return Err(mismatch("depth image", v.depth.width, v.depth.height));
            }
            let n = size.0 as usize * size.1 as usize;
            if v.depth.data.len() != n {
                return Err(FrameError::BadLength {
                    view: i,
                    what: "depth image",
                    expected: n,
                    found: v.depth.data.len(),
                });
            }
            let these = (v.color.is_some(), v.features.is_some(), v.mask.is_some());
            for (what, a, b) in [
                ("a colour image", these.0, layers.0),
                ("a descriptor map", these.1, layers.1),
                ("an instance mask", these.2, layers.2),
            ] {
                if a != b {
                    let (has, has_not) = if a { ("has", "lacks it") } else { ("lacks", "has it") };
                    return Err(FrameError::MissingLayer { view: i, what, has, has_not });
                }
            }
            if let Some(c) = &v.color {
                if (c.width, c.height) != size {
                    return Err(mismatch("colour image", c.width, c.height));
                }
                if c.channels != 3 {
                    return Err(FrameError::BadMap {
                        view: i,
                        what: "colour image",
                        width: c.width,
                        height: c.height,
                        channels: c.channels,
                    });
                }
                c.check(i, "colour image", size)?;
            }
            if let Some(f) = &v.features {
                f.check(i, "descriptor map", size)?;
                let expected = width0.unwrap_or(f.channels);
                if f.channels != expected {
                    return Err(FrameError::FeatureWidthMismatch { view: i, expected, found: f.channels });
                }
            }
            if let Some(m) = &v.mask {
                if (m.width, m.height) != size {
                    return Err(mismatch("instance mask", m.width, m.height));
                }
                if m.labels.len() != n {
                    return Err(FrameError::BadLength {
                        view: i,
                        what: "instance mask",
                        expected: n,
                        found: m.labels.len(),
                    });
                }
            }
        }
        Ok(Self { views })
    }

    /// The views, in camera order.
    pub fn views(&self) -> &[View] {
        &self.views
    }

    /// Descriptor channels, when the frame has descriptor maps.
    pub fn feature_channels(&self) -> Option<usize> {
        self.views[0].features.as_ref().map(|f| f.channels)
    }

    /// Whether the frame has colour images.
    pub fn has_color(&self) -> bool {
        self.views[0].color.is_some()
    }

    /// Instance channels (background plus the largest label over all views), when the frame has
    /// masks.
    pub fn instance_channels(&self) -> Option<usize> {
        self.views[0].mask.as_ref()?;
        let max = self
            .views
            .iter()
            .filter_map(|v| v.mask.as_ref())
            .flat_map(|m| m.labels.iter().copied().chain(m.instances.iter().map(|i| i.id)))
            .max()
            .unwrap_or(0);
        Some(max as usize + 1)
    }
}
