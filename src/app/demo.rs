//! The main job on a scene (by default the bundled `data/tabletop`): fuse a frame, evaluate a
//! grid over the workspace, extract the surface points, and write them as PLY point clouds
//! coloured by fused RGB, by consistent instance (after association across views) and by a PCA
//! projection of the fused descriptors.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use glam::Vec3;

use super::AppError;
use crate::association;
use crate::field::{BackendChoice, Engine, Outputs, VoxelGrid};
use crate::io;
use crate::mesh::{self, ColorMode};
use crate::output;
use crate::scene::Scene;

/// Demo settings.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// The scene folder.
    pub scene: PathBuf,
    /// The frame.
    pub frame: usize,
    /// Where the files go.
    pub out: PathBuf,
    /// The backend.
    pub backend: BackendChoice,
    /// Grid step in metres.
    pub step: f32,
    /// DINOv2 weights to compute every descriptor map with (frames and goal) from the colour
    /// images, instead of the recorded maps.
    pub features: Option<PathBuf>,
    /// The precision the engine holds that model at.
    pub precision: crate::engine::VitPrecision,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            scene: PathBuf::from("data/tabletop"),
            frame: 0,
            out: PathBuf::from("out/demo"),
            backend: BackendChoice::Auto,
            step: 0.004,
            features: None,
            precision: crate::engine::VitPrecision::F32,
        }
    }
}

/// What the demo did.
#[derive(Debug, Clone)]
pub struct DemoReport {
    /// Backend and adapter.
    pub backend: String,
    /// Why the backend differs from the one asked for, if it does.
    pub note: Option<String>,
    /// Views and descriptor width.
    pub views: usize,
    /// Descriptor channels (0 when none).
    pub feature_channels: usize,
    /// Grid shape.
    pub grid: [usize; 3],
    /// Surface points found.
    pub surface_points: usize,
    /// Mesh vertices and triangles.
    pub mesh: (usize, usize),
    /// Time for marching cubes.
    pub mesh_time: Duration,
    /// The consistent instances, one line each.
    pub instances: Vec<String>,
    /// Time to associate the instance masks.
    pub association: Duration,
    /// Time to read the frame.
    pub load: Duration,
    /// Time to upload it.
    pub upload: Duration,
    /// Time to evaluate the grid.
    pub grid_time: Duration,
    /// Time to query descriptors at the surface.
    pub surface_time: Duration,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Keypoint tracking over the scene's frames, one line per frame and instance (with the
    /// error against `truth.json` when the scene has one).
    pub tracking: Vec<String>,
    /// Planning towards the goal image, one line per instance (with the error against the
    /// goal pose in `truth.json` when the scene has one).
    pub planning: Vec<String>,
}

impl std::fmt::Display for DemoReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        writeln!(f, "backend   {}", self.backend)?;
        writeln!(f, "frame     {} views, {} descriptor channels", self.views, self.feature_channels)?;
        let cells: usize = self.grid.iter().product();
        writeln!(
            f,
            "grid      {}×{}×{} = {} cells in {:.1} ms ({:.2} M points/s)",
            self.grid[0],
            self.grid[1],
            self.grid[2],
            cells,
            ms(self.grid_time),
            cells as f64 / self.grid_time.as_secs_f64() / 1e6
        )?;
        writeln!(f, "surface   {} points, descriptors fused in {:.1} ms", self.surface_points, ms(self.surface_time))?;
        writeln!(
            f,
            "mesh      {} vertices, {} triangles, marching cubes in {:.1} ms",
            self.mesh.0,
            self.mesh.1,
            ms(self.mesh_time)
        )?;
        if !self.instances.is_empty() {
            writeln!(
                f,
                "instances {} in {:.1} ms: {}",
                self.instances.len(),
                ms(self.association),
                self.instances.join(", ")
            )?;
        }
        for line in &self.tracking {
            writeln!(f, "tracking  {line}")?;
        }
        for line in &self.planning {
            writeln!(f, "planning  {line}")?;
        }
        writeln!(f, "times     load {:.1} ms, upload {:.1} ms", ms(self.load), ms(self.upload))?;
        for file in &self.files {
            writeln!(f, "wrote     {}", file.display())?;
        }
        Ok(())
    }
}

/// Runs the demo.
pub fn run(options: &DemoOptions) -> Result<DemoReport, AppError> {
    let t = Instant::now();
    let scene = Scene::open(&options.scene)?;
    let model = match &options.features {
        Some(path) => Some(crate::dinov2::Dinov2::load(path)?.with_precision(options.precision)),
        None => None,
    };
    let engine = Engine::new(options.backend)?;
    // With DINOv2 on a GPU engine the field computes the maps on the device at upload.
    let mut field = super::device_field(&engine, scene.field_params(), model.as_ref())?;
    let on_device = field.descriptor_source().is_some();
    let frame = super::field_frame(&scene, options.frame, crate::field::Layers::ALL, model.as_ref(), on_device)?;
    let load = t.elapsed();
    let workspace = scene.workspace();
    // Consistent instance ids across views, so the instance field has one channel per object.
    let t = Instant::now();
    let association = match frame.instance_channels() {
        Some(_) => Some(association::associate_in_scene(&scene, &frame)?),
        None => None,
    };
    let association_time = t.elapsed();
    let frame = match &association {
        Some(a) => a.apply(&frame)?,
        None => frame,
    };
    let upload = field.upload(&frame)?.upload;
    let channels = field.info().and_then(|i| i.feature_channels);

    let grid = VoxelGrid::new(workspace.min, workspace.max, options.step)?;
    let want = Outputs { color: frame.has_color(), instance: association.is_some(), ..Outputs::GEOMETRY };
    let t = Instant::now();
    let g = field.query_grid(&grid, want, |_, _| {})?;
    let grid_time = t.elapsed();
    let (dist, valid) = (g.dist.as_deref().unwrap_or_default(), g.valid.as_deref().unwrap_or_default());
    // A cell centre is on the surface when the zero level passes within half a cell of it.
    let threshold = 0.5 * options.step;
    let surface: Vec<usize> = (0..grid.len()).filter(|&i| valid[i] && dist[i].abs() < threshold).collect();
    let points: Vec<Vec3> = surface.iter().map(|&i| grid.point(i)).collect();

    io::create_dir(&options.out)?;
    let mut files = Vec::new();
    let write = |files: &mut Vec<PathBuf>, name: &str, colors: Vec<[u8; 3]>| -> Result<(), AppError> {
        let path = options.out.join(name);
        io::ply::write_points(&path, &points, &colors)?;
        files.push(path);
        Ok(())
    };
    if let Some(c) = &g.color {
        write(&mut files, "surface_rgb.ply", surface.iter().map(|&i| output::to_rgb8(&c[i * 3..i * 3 + 3])).collect())?;
    }
    if let Some(argmax) = g.instance_argmax() {
        write(
            &mut files,
            "surface_instance.ply",
            surface.iter().map(|&i| output::instance_color(argmax[i].0)).collect(),
        )?;
    }
    // The mesh from the same grid: no second evaluation.
    let t = Instant::now();
    let mesh = mesh::from_grid(&grid, &g, mesh::Surface::Observed.unseen(field.params().mu))?;
    let mesh_time = t.elapsed();
    // Rendered from the first camera and the goal camera: the others' are left out.
    let mut cameras = mesh::pipeline::cameras(&frame, scene.goal_camera()?);
    cameras.drain(1..frame.views().len());
    let render = |files: &mut Vec<PathBuf>, name: &str, colors: &[[u8; 3]]| -> Result<(), AppError> {
        let written =
            mesh::pipeline::write_files(&options.out.join(format!("{name}.ply")), &mesh, colors, &[], &cameras)?;
        files.push(written.ply);
        files.extend(written.renders);
        Ok(())
    };
    if frame.has_color() {
        render(&mut files, "mesh_rgb", &mesh::vertex_colors(&field, &mesh.positions, ColorMode::Rgb, None)?)?;
    }
    if association.is_some() {
        render(&mut files, "mesh_instance", &mesh::vertex_colors(&field, &mesh.positions, ColorMode::Instance, None)?)?;
    }
    let mut surface_time = Duration::ZERO;
    let mut feature_channels = 0;
    if let Some(c) = channels {
        feature_channels = c;
        // Fuse the descriptors projected to 3 PCA components (exact by linearity; fitted on the
        // mesh's vertices, as `mesh` does), then min-max normalise each component, over the
        // surface points and over the mesh vertices.
        let pca = mesh::pca_projection(&field, &mesh.positions, None)?;
        field.upload_projected(&frame, Some(&pca))?;
        let t = Instant::now();
        let f = field.query(&points, Outputs::FEATURES)?;
        surface_time = t.elapsed();
        write(&mut files, "surface_pca.ply", output::pca_colors(&f.features.unwrap_or_default(), 3))?;
        let v = field.query(&mesh.positions, Outputs::FEATURES)?;
        render(&mut files, "mesh_pca", &output::pca_colors(&v.features.unwrap_or_default(), 3))?;
    }
    drop(field);
    let (tracking, planning) = if scene.frames().len() > 1 && channels.is_some() && association.is_some() {
        let m = model.as_ref();
        let (lines, seq) = track_sequence(&scene, &engine, m, &options.out.join("tracking"), &mut files)?;
        let planning = match scene.goal()? {
            Some(goal) => plan_goal(&scene, &engine, &seq, (goal, m), &options.out.join("rearrange"), &mut files)?,
            None => Vec::new(),
        };
        (lines, planning)
    } else {
        (Vec::new(), Vec::new())
    };
    Ok(DemoReport {
        tracking,
        planning,
        backend: engine.describe().to_string(),
        note: engine.note().map(str::to_string),
        views: frame.views().len(),
        feature_channels,
        grid: grid.shape(),
        surface_points: points.len(),
        mesh: (mesh.positions.len(), mesh.triangles.len()),
        mesh_time,
        instances: association
            .map(|a| a.instances.iter().map(|i| format!("{} {} ({} views)", i.id, i.label, i.views.len())).collect())
            .unwrap_or_default(),
        association: association_time,
        load,
        upload,
        grid_time,
        surface_time,
        files,
    })
}

/// Tracks every instance over all frames (SPEC §4), writes the results under `dir`, and
/// reports per frame and instance the held fraction and, against `truth.json`, the keypoint
/// error (true pose change applied to the first frame's keypoints).
fn track_sequence(
    scene: &Scene,
    engine: &Engine,
    model: Option<&crate::dinov2::Dinov2>,
    dir: &Path,
    files: &mut Vec<PathBuf>,
) -> Result<(Vec<String>, super::sequence::Sequence), AppError> {
    let all = scene.frames();
    let options = super::sequence::SequenceOptions {
        frames: (all[0], all[all.len() - 1]),
        instances: Vec::new(),
        keypoints: crate::keypoints::KeypointParams::default(),
        source: crate::keypoints::CandidateSource::Cloud,
        track: crate::tracking::TrackParams::default(),
    };
    let seq = super::sequence::track_with(scene, engine, &options, model, |_, _| {})?;
    files.extend(super::sequence::write(scene, &seq, dir)?);
    let truth = crate::scene::truth::Truth::load(scene.root())?;
    let mut lines = vec![format!(
        "{} instances × {} keypoints, initialised in {:.1} ms; per frame {:?} ms",
        seq.instances.len(),
        options.keypoints.count,
        seq.init_time.as_secs_f64() * 1e3,
        seq.frame_times.iter().map(|t| (t.as_secs_f64() * 1e4).round() / 10.0).collect::<Vec<_>>()
    )];
    for (f, &t) in seq.frames.iter().enumerate().skip(1) {
        for inst in &seq.instances {
            let step = &inst.steps[f];
            let mut line = format!(
                "frame {t} {} {}: held {:.2}{}",
                inst.id,
                inst.label,
                step.held,
                if step.lost { " LOST" } else { "" }
            );
            if let Some(truth) = &truth {
                if let Some(o) = truth.object_of(seq.frames[0], &inst.views) {
                    let (p0, pt) = (truth.poses[seq.frames[0]][o], truth.poses[t][o]);
                    let (mean, worst) = truth.keypoint_error(o, seq.frames[0], t, &inst.keypoints.points, &step.points);
                    let moved = (pt.position - p0.position).length();
                    line.push_str(&format!(
                        ", moved {:.1} mm, keypoint error vs truth mean {:.2} mm, worst {:.2} mm",
                        moved * 1e3,
                        mean * 1e3,
                        worst * 1e3
                    ));
                }
            }
            lines.push(line);
        }
    }
    Ok((lines, seq))
}

/// Runs a rearrangement session ([`crate::rearrange`]) over the scene's frames towards the goal
/// image and writes its decision under `dir` (`action.{json,png}`); reports the action, its
/// reason, and per object the planned motion and, against `truth.json`, how far the plan leaves
/// it from its goal pose (objects the goal does not move should stay where they are).
fn plan_goal(
    scene: &Scene,
    engine: &Engine,
    seq: &super::sequence::Sequence,
    (goal, model): (crate::goal::Goal, Option<&crate::dinov2::Dinov2>),
    dir: &Path,
    files: &mut Vec<PathBuf>,
) -> Result<Vec<String>, AppError> {
    use crate::rearrange::RearrangeSettings;
    // The keypoints the demo tracks with (100): on the bundled goal the moved mug's plan lands
    // half as far from its true goal pose as with the session's default 40.
    let mut settings =
        RearrangeSettings { workspace: scene.workspace(), field: scene.field_params(), ..Default::default() };
    settings.keypoints = crate::keypoints::KeypointParams::default();
    let run = super::rearrange::run_with(scene, engine, goal, &seq.frames, settings, model, |_| {})?;
    files.extend(super::rearrange::write(&run, dir)?);
    let d = &run.decision;
    let t = *seq.frames.last().unwrap_or(&0);
    let truth = crate::scene::truth::Truth::load(scene.root())?;
    let mut lines = vec![format!(
        "frame {t}: {}{} in {:.1} ms, because {}",
        d.action.kind(),
        d.action.object().map_or(String::new(), |o| format!(" object {o}")),
        d.time.as_secs_f64() * 1e3,
        d.reason
    )];
    for c in &d.candidates {
        let Some(p) = &c.plan else {
            lines.push(format!("{} {}: {}", c.id, c.label, c.status.name()));
            continue;
        };
        let mut line = format!(
            "{} {} ({}): task loss {:.1} → {:.1} px², moves {:.1} mm, turns {:.1}°",
            c.id,
            c.label,
            c.status.name(),
            p.initial_cost,
            p.cost.last().copied().unwrap_or(f32::NAN),
            c.moved_m * 1e3,
            c.turned_deg
        );
        let views = seq.instances.iter().find(|i| i.id == c.id).map(|i| &i.views);
        if let (Some(truth), Some(views)) = (&truth, views) {
            if let Some(object) = truth.object_of(seq.frames[0], views) {
                let target = match &truth.goal {
                    Some(g) if g.object == object => Some(g.pose),
                    Some(_) => Some(truth.poses[t][object]),
                    None => None,
                };
                if let Some(target) = target {
                    let (dp, da) = truth.pose_error(object, t, p.transform, &target);
                    line.push_str(&format!("; vs truth goal pose: {:.1} mm, {:.1}°", dp * 1e3, da.to_degrees()));
                }
            }
        }
        lines.push(line);
    }
    Ok(lines)
}
