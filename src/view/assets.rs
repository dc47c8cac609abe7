//! The page, its script and its styles, built into the binary (nothing is fetched from elsewhere at
//! run time). Plain WebGL2, no build step: see docs/viewer.md.

/// The page.
pub const INDEX_HTML: &str = include_str!("assets/index.html");
/// The viewer: loading the pyramid, drawing, orbit controls, cameras and the view panel.
pub const VIEWER_JS: &str = include_str!("assets/viewer.js");
/// Its styles.
pub const VIEWER_CSS: &str = include_str!("assets/viewer.css");
