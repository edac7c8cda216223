//! ROS map_server maps (YAML + PGM). Implemented by the ros-map work item.
use super::{MapError, StaticMap};
use std::path::Path;

/// A loaded occupancy-grid map turned into obstacle rectangles.
#[derive(Debug, Clone)]
pub struct RosMap {
    pub obstacles: StaticMap,
    pub resolution: f64,
    pub origin: [f64; 3],
    pub width: usize,
    pub height: usize,
}

impl RosMap {
    /// World extent of the grid: [x_min, y_min, x_max, y_max].
    pub fn extent(&self) -> [f64; 4] {
        [
            self.origin[0],
            self.origin[1],
            self.origin[0] + self.width as f64 * self.resolution,
            self.origin[1] + self.height as f64 * self.resolution,
        ]
    }
}

pub fn load(path: &Path) -> Result<RosMap, MapError> {
    Err(MapError::Format { path: path.display().to_string(), msg: "ROS maps are not supported yet".into() })
}
