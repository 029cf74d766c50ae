//! Reading a nuScenes table set (`<dataroot>/<version>/*.json`, one JSON list per table) into
//! typed records with token indexes.
//!
//! Only the fields the 2D export needs are read; every other field is ignored, so versions with
//! added fields (nuScenes-H rows still carry the devkit's in-memory `data`, `anns`, `channel`,
//! `sensor_modality`, `category_name`) load as they are. Timestamps may be integers or floats.
//! Every reference the export follows is resolved at load time, and a dangling one is an error
//! that names the table, the row, its token and the missing token. Links the export never follows
//! (`prev`/`next`, `scene.first_sample_token`, visibility tokens) are not checked: nuScenes-H
//! leaves some of them dangling.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Deserialize;

use crate::{json, DataError};

#[derive(Debug, Clone, Deserialize)]
pub struct Scene {
    pub token: String,
    pub name: String,
    #[serde(default)]
    pub description: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Sample {
    pub token: String,
    pub timestamp: f64,
    pub scene_token: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct SampleData {
    pub token: String,
    pub sample_token: String,
    pub ego_pose_token: String,
    pub calibrated_sensor_token: String,
    pub timestamp: f64,
    pub is_key_frame: bool,
    pub filename: String,
    #[serde(default)]
    pub width: f64,
    #[serde(default)]
    pub height: f64,
}

#[derive(Debug, Clone, Deserialize)]
pub struct SampleAnnotation {
    pub token: String,
    pub sample_token: String,
    pub instance_token: String,
    /// `"1"`..`"4"` in nuScenes, `""` where no visibility was annotated.
    pub visibility_token: String,
    #[serde(default)]
    pub attribute_tokens: Vec<String>,
    pub translation: [f64; 3],
    /// `(width, length, height)` in metres.
    pub size: [f64; 3],
    /// `(w, x, y, z)`.
    pub rotation: [f64; 4],
    #[serde(default)]
    pub num_lidar_pts: i64,
    #[serde(default)]
    pub num_radar_pts: i64,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Instance {
    pub token: String,
    pub category_token: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Category {
    pub token: String,
    pub name: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct CalibratedSensor {
    pub token: String,
    pub sensor_token: String,
    /// Sensor → ego translation.
    pub translation: [f64; 3],
    /// Sensor → ego rotation `(w, x, y, z)`.
    pub rotation: [f64; 4],
    /// 3×3 for cameras, empty for other sensors.
    #[serde(default)]
    pub camera_intrinsic: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Sensor {
    pub token: String,
    pub channel: String,
    pub modality: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct EgoPose {
    pub token: String,
    #[serde(default)]
    pub timestamp: f64,
    /// Ego → global translation.
    pub translation: [f64; 3],
    /// Ego → global rotation `(w, x, y, z)`.
    pub rotation: [f64; 4],
}

/// A table row with a `token`.
pub trait Row {
    fn token(&self) -> &str;
}

macro_rules! rows {
    ($($t:ty),*) => {$(impl Row for $t {
        fn token(&self) -> &str {
            &self.token
        }
    })*};
}
rows!(
    Scene,
    Sample,
    SampleData,
    SampleAnnotation,
    Instance,
    Category,
    CalibratedSensor,
    Sensor,
    EgoPose
);

/// A loaded table set. Rows keep their file order; `*_of` vectors hold resolved references as row
/// positions.
#[derive(Debug, Clone)]
pub struct NuScenes {
    /// `<dataroot>/<version>`.
    pub dir: PathBuf,
    pub dataroot: PathBuf,
    pub version: String,
    pub scene: Vec<Scene>,
    pub sample: Vec<Sample>,
    pub sample_data: Vec<SampleData>,
    pub sample_annotation: Vec<SampleAnnotation>,
    pub instance: Vec<Instance>,
    pub category: Vec<Category>,
    pub calibrated_sensor: Vec<CalibratedSensor>,
    pub sensor: Vec<Sensor>,
    pub ego_pose: Vec<EgoPose>,
    /// sample → scene.
    pub sample_scene: Vec<usize>,
    /// sample_data → (sample, calibrated_sensor, ego_pose).
    pub sd_sample: Vec<usize>,
    pub sd_cs: Vec<usize>,
    pub sd_pose: Vec<usize>,
    /// calibrated_sensor → sensor.
    pub cs_sensor: Vec<usize>,
    /// sample_annotation → (sample, instance); instance → category.
    pub ann_sample: Vec<usize>,
    pub ann_instance: Vec<usize>,
    pub instance_category: Vec<usize>,
    /// The annotations of every sample, in sample_annotation table order (the devkit's
    /// `sample['anns']`, rebuilt on load whatever the file's `anns` field says).
    pub sample_anns: Vec<Vec<usize>>,
}

/// The tables [`NuScenes::load`] reads (the others, e.g. `log`, `map`, `attribute`, are not
/// needed by the export).
pub const TABLES: [&str; 9] = [
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "instance",
    "category",
    "calibrated_sensor",
    "sensor",
    "ego_pose",
];

fn read_table<T: DeserializeOwned>(dir: &Path, table: &str) -> Result<Vec<T>, DataError> {
    let path = dir.join(format!("{table}.json"));
    if !path.is_file() {
        let have: Vec<String> = std::fs::read_dir(dir)
            .map(|rd| {
                let mut v: Vec<String> = rd
                    .filter_map(Result::ok)
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.ends_with(".json"))
                    .collect();
                v.sort();
                v
            })
            .unwrap_or_default();
        return Err(DataError::invalid(
            path.display().to_string(),
            format!(
                "table `{table}` is missing: a nuScenes version directory needs {} ({})",
                TABLES.map(|t| format!("{t}.json")).join(", "),
                if have.is_empty() {
                    format!("{} has no .json file", dir.display())
                } else {
                    format!("{} has: {}", dir.display(), have.join(", "))
                }
            ),
        ));
    }
    json::read(&path)
}

/// token → row position; a repeated token is an error.
fn index<'a>(
    dir: &Path,
    table: &str,
    tokens: impl Iterator<Item = &'a str>,
) -> Result<HashMap<&'a str, usize>, DataError> {
    let mut m = HashMap::new();
    for (i, t) in tokens.enumerate() {
        if let Some(j) = m.insert(t, i) {
            return Err(DataError::invalid(
                dir.join(format!("{table}.json")).display().to_string(),
                format!("token {t:?} appears twice (rows {j} and {i})"),
            ));
        }
    }
    Ok(m)
}

/// Resolve the reference `field` of every row of `table` into `target`.
fn resolve<T: Row>(
    dir: &Path,
    table: &str,
    rows: &[T],
    field: &str,
    reference: impl Fn(&T) -> &str,
    target: &str,
    target_index: &HashMap<&str, usize>,
) -> Result<Vec<usize>, DataError> {
    rows.iter()
        .enumerate()
        .map(|(i, r)| {
            let t = reference(r);
            target_index.get(t).copied().ok_or_else(|| {
                DataError::invalid(
                    dir.join(format!("{table}.json")).display().to_string(),
                    format!(
                        "row {i} (token {:?}): {field} {t:?} is not a token of table `{target}` ({target}.json)",
                        r.token()
                    ),
                )
            })
        })
        .collect()
}

impl NuScenes {
    /// Load `<dataroot>/<version>/`. Any version directory works (`v1.0-mini`, `v1.0-trainval`,
    /// nuScenes-H's `interp_12Hz_trainval`, ...).
    pub fn load(dataroot: &Path, version: &str) -> Result<Self, DataError> {
        let dir = dataroot.join(version);
        if !dir.is_dir() {
            let have: Vec<String> = std::fs::read_dir(dataroot)
                .map(|rd| {
                    let mut v: Vec<String> = rd
                        .filter_map(Result::ok)
                        .filter(|e| e.path().join("sample_data.json").is_file())
                        .map(|e| e.file_name().to_string_lossy().into_owned())
                        .collect();
                    v.sort();
                    v
                })
                .unwrap_or_default();
            return Err(DataError::invalid(
                dir.display().to_string(),
                format!(
                    "no version directory `{version}` under the data root{}",
                    if have.is_empty() {
                        String::new()
                    } else {
                        format!(" (versions there: {})", have.join(", "))
                    }
                ),
            ));
        }
        let scene: Vec<Scene> = read_table(&dir, "scene")?;
        let sample: Vec<Sample> = read_table(&dir, "sample")?;
        let sample_data: Vec<SampleData> = read_table(&dir, "sample_data")?;
        let sample_annotation: Vec<SampleAnnotation> = read_table(&dir, "sample_annotation")?;
        let instance: Vec<Instance> = read_table(&dir, "instance")?;
        let category: Vec<Category> = read_table(&dir, "category")?;
        let calibrated_sensor: Vec<CalibratedSensor> = read_table(&dir, "calibrated_sensor")?;
        let sensor: Vec<Sensor> = read_table(&dir, "sensor")?;
        let ego_pose: Vec<EgoPose> = read_table(&dir, "ego_pose")?;

        let d = &dir;
        let i_scene = index(d, "scene", scene.iter().map(|r| r.token.as_str()))?;
        let i_sample = index(d, "sample", sample.iter().map(|r| r.token.as_str()))?;
        index(
            d,
            "sample_data",
            sample_data.iter().map(|r| r.token.as_str()),
        )?;
        index(
            d,
            "sample_annotation",
            sample_annotation.iter().map(|r| r.token.as_str()),
        )?;
        let i_instance = index(d, "instance", instance.iter().map(|r| r.token.as_str()))?;
        let i_category = index(d, "category", category.iter().map(|r| r.token.as_str()))?;
        let i_cs = index(
            d,
            "calibrated_sensor",
            calibrated_sensor.iter().map(|r| r.token.as_str()),
        )?;
        let i_sensor = index(d, "sensor", sensor.iter().map(|r| r.token.as_str()))?;
        let i_pose = index(d, "ego_pose", ego_pose.iter().map(|r| r.token.as_str()))?;

        let sample_scene = resolve(
            d,
            "sample",
            &sample,
            "scene_token",
            |r| r.scene_token.as_str(),
            "scene",
            &i_scene,
        )?;
        let sd_sample = resolve(
            d,
            "sample_data",
            &sample_data,
            "sample_token",
            |r| r.sample_token.as_str(),
            "sample",
            &i_sample,
        )?;
        let sd_cs = resolve(
            d,
            "sample_data",
            &sample_data,
            "calibrated_sensor_token",
            |r| r.calibrated_sensor_token.as_str(),
            "calibrated_sensor",
            &i_cs,
        )?;
        let sd_pose = resolve(
            d,
            "sample_data",
            &sample_data,
            "ego_pose_token",
            |r| r.ego_pose_token.as_str(),
            "ego_pose",
            &i_pose,
        )?;
        let cs_sensor = resolve(
            d,
            "calibrated_sensor",
            &calibrated_sensor,
            "sensor_token",
            |r| r.sensor_token.as_str(),
            "sensor",
            &i_sensor,
        )?;
        let ann_sample = resolve(
            d,
            "sample_annotation",
            &sample_annotation,
            "sample_token",
            |r| r.sample_token.as_str(),
            "sample",
            &i_sample,
        )?;
        let ann_instance = resolve(
            d,
            "sample_annotation",
            &sample_annotation,
            "instance_token",
            |r| r.instance_token.as_str(),
            "instance",
            &i_instance,
        )?;
        let instance_category = resolve(
            d,
            "instance",
            &instance,
            "category_token",
            |r| r.category_token.as_str(),
            "category",
            &i_category,
        )?;
        let mut sample_anns = vec![Vec::new(); sample.len()];
        for (a, &s) in ann_sample.iter().enumerate() {
            sample_anns[s].push(a);
        }
        Ok(Self {
            dataroot: dataroot.to_path_buf(),
            version: version.to_string(),
            scene,
            sample,
            sample_data,
            sample_annotation,
            instance,
            category,
            calibrated_sensor,
            sensor,
            ego_pose,
            sample_scene,
            sd_sample,
            sd_cs,
            sd_pose,
            cs_sensor,
            ann_sample,
            ann_instance,
            instance_category,
            sample_anns,
            dir,
        })
    }

    /// The sensor of a sample_data row.
    pub fn sd_sensor(&self, sd: usize) -> &Sensor {
        &self.sensor[self.cs_sensor[self.sd_cs[sd]]]
    }

    /// The full category name of an annotation (`vehicle.car`, `human.pedestrian.adult`, ...).
    pub fn ann_category(&self, a: usize) -> &str {
        &self.category[self.instance_category[self.ann_instance[a]]].name
    }

    /// The scene of a sample_data row (through its sample).
    pub fn sd_scene(&self, sd: usize) -> usize {
        self.sample_scene[self.sd_sample[sd]]
    }

    /// The camera channels present (sensors of modality `camera`), sorted.
    pub fn camera_channels(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .sensor
            .iter()
            .filter(|s| s.modality == "camera")
            .map(|s| s.channel.clone())
            .collect();
        v.sort();
        v.dedup();
        v
    }
}
