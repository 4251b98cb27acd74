//! The 2D robot worlds of CLIP Snake: a five-segment Snake and an Octopus, simulated with rapier2d.
//!
//! The study used Box2D; rapier2d plays its part here. There is no gravity (a top-down view) and a
//! fixed time step. The Snake is five rectangles in a line joined by four revolute joints driven
//! by velocity motors with a force limit; the Octopus is a fixed square hull (always red) with
//! four arms on revolute motors. Every part carries its own RGB colour, which the agent changes
//! as part of its action. Walls keep the robot inside the camera's view. Everything is
//! deterministic for a seed: the same seed gives the same resets and, for the same actions, the
//! same trajectory.

use rand::{Rng, SeedableRng, rngs::StdRng};
use rapier2d::prelude::*;

/// Parts of either robot (Snake segments, or Octopus hull plus four arms).
pub const PARTS: usize = 5;
/// Motorised joints of either robot.
pub const JOINTS: usize = 4;
/// Half the side of the square arena, in world units; the camera sees exactly the arena.
pub(crate) const ARENA: f32 = 3.2;
/// Length of a Snake segment or an Octopus arm.
pub const SEGMENT_LENGTH: f32 = 1.0;
/// Width of a Snake segment or an Octopus arm.
pub const SEGMENT_WIDTH: f32 = 0.36;
/// Side of the Octopus hull.
pub(crate) const HULL_SIDE: f32 = 0.9;
/// Largest joint speed a full action asks for, rad/s.
pub(crate) const MAX_JOINT_SPEED: f32 = 4.0;
/// Largest colour change per step and channel (0..255 scale).
pub(crate) const MAX_COLOR_DELTA: f32 = 10.0;
/// Seconds of simulated time per environment step.
const STEP_SECONDS: f32 = 0.05;
/// Physics sub-steps per environment step.
const SUBSTEPS: usize = 2;
/// How hard a joint motor drives towards its target speed (rapier's motor damping factor).
const MOTOR_GAIN: f32 = 100.0;
/// The force limit of each joint motor.
const MOTOR_MAX_FORCE: f32 = 500.0;
/// The Octopus hull's fixed colour.
pub(crate) const HULL_COLOR: [f32; 3] = [220.0, 30.0, 30.0];

/// Which robot a world holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Robot {
    /// Five segments in a line.
    Snake,
    /// A fixed red hull with four arms.
    Octopus,
}

impl std::str::FromStr for Robot {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "snake" => Ok(Self::Snake),
            "octopus" => Ok(Self::Octopus),
            other => Err(format!("unknown robot {other:?} (snake or octopus)")),
        }
    }
}

/// Where one part is and what it looks like.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Part {
    /// Centre x, world units.
    pub x: f32,
    /// Centre y, world units (up).
    pub y: f32,
    /// Rotation, radians.
    pub angle: f32,
    /// Full length along its own x axis.
    pub length: f32,
    /// Full width along its own y axis.
    pub width: f32,
    /// RGB colour, each channel in [0, 255].
    pub color: [f32; 3],
}

/// One robot in its physics world.
pub struct World {
    robot: Robot,
    physics: PhysicsWorld,
    bodies: [RigidBodyHandle; PARTS],
    joints: [ImpulseJointHandle; JOINTS],
    colors: [[f32; 3]; PARTS],
}

impl World {
    /// A robot in a random pose with random colours, drawn from `rng`.
    pub(crate) fn new(robot: Robot, rng: &mut StdRng) -> Self {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::ZERO;
        physics.integration_parameters.dt = STEP_SECONDS / SUBSTEPS as f32;
        physics.integration_parameters.num_solver_iterations = 8;
        add_walls(&mut physics);
        let (bodies, joints) = match robot {
            Robot::Snake => build_snake(&mut physics, rng),
            Robot::Octopus => build_octopus(&mut physics, rng),
        };
        let mut colors = [[0.0; 3]; PARTS];
        for c in &mut colors {
            *c = [
                rng.random_range(0.0..=255.0),
                rng.random_range(0.0..=255.0),
                rng.random_range(0.0..=255.0),
            ];
        }
        if robot == Robot::Octopus {
            colors[0] = HULL_COLOR;
        }
        Self {
            robot,
            physics,
            bodies,
            joints,
            colors,
        }
    }

    /// Paints every part `rgb` (the Octopus's hull stays red): a one-colour start, as the order
    /// tasks' episodes begin.
    pub fn paint(&mut self, rgb: [f32; 3]) {
        let skip = usize::from(self.robot == Robot::Octopus);
        for c in self.colors.iter_mut().skip(skip) {
            *c = rgb;
        }
    }

    /// A world reset from `seed` alone.
    pub fn seeded(robot: Robot, seed: u64) -> Self {
        Self::new(robot, &mut StdRng::seed_from_u64(seed))
    }

    /// Applies one action and advances the simulation by `STEP_SECONDS` (0.05 s).
    ///
    /// `speeds` are joint speed commands and `color_deltas` colour changes per part, each action
    /// value clipped to [-1, 1] and scaled by `MAX_JOINT_SPEED` and `MAX_COLOR_DELTA`; colours
    /// are clipped to [0, 255]. The Octopus hull keeps its colour.
    pub fn step(&mut self, speeds: &[f32; JOINTS], color_deltas: &[[f32; 3]; PARTS]) {
        for (handle, &speed) in self.joints.iter().zip(speeds) {
            let target = speed.clamp(-1.0, 1.0) * MAX_JOINT_SPEED;
            if let Some(joint) = self.physics.impulse_joints.get_mut(*handle, true) {
                joint
                    .data
                    .set_motor_velocity(JointAxis::AngX, target, MOTOR_GAIN);
            }
        }
        for (i, (color, delta)) in self.colors.iter_mut().zip(color_deltas).enumerate() {
            if self.robot == Robot::Octopus && i == 0 {
                continue;
            }
            for (c, d) in color.iter_mut().zip(delta) {
                *c = (*c + d.clamp(-1.0, 1.0) * MAX_COLOR_DELTA).clamp(0.0, 255.0);
            }
        }
        for _ in 0..SUBSTEPS {
            self.physics.step();
        }
    }

    /// Every part's pose and colour, in observation order.
    pub fn parts(&self) -> [Part; PARTS] {
        std::array::from_fn(|i| {
            let body = &self.physics.bodies[self.bodies[i]];
            let t = body.translation();
            let (length, width) = if self.robot == Robot::Octopus && i == 0 {
                (HULL_SIDE, HULL_SIDE)
            } else {
                (SEGMENT_LENGTH, SEGMENT_WIDTH)
            };
            Part {
                x: t.x,
                y: t.y,
                angle: body.rotation().angle(),
                length,
                width,
                color: self.colors[i],
            }
        })
    }

    /// Joint angles (relative rotation of the two parts each joint links), radians in (-pi, pi].
    pub(crate) fn joint_angles(&self) -> [f32; JOINTS] {
        let parts = self.parts();
        std::array::from_fn(|j| {
            let (a, b) = match self.robot {
                Robot::Snake => (j, j + 1),
                Robot::Octopus => (0, j + 1),
            };
            wrap_angle(parts[b].angle - parts[a].angle)
        })
    }
}

/// Wraps an angle into (-pi, pi].
pub(crate) fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI { w + TAU } else { w }
}

fn add_walls(physics: &mut PhysicsWorld) {
    let t = 0.5;
    for (x, y, hx, hy) in [
        (0.0, ARENA + t, ARENA + 2.0 * t, t),
        (0.0, -ARENA - t, ARENA + 2.0 * t, t),
        (ARENA + t, 0.0, t, ARENA + 2.0 * t),
        (-ARENA - t, 0.0, t, ARENA + 2.0 * t),
    ] {
        physics
            .colliders
            .insert(ColliderBuilder::cuboid(hx, hy).translation(Vector::new(x, y)));
    }
}

fn part_body(
    physics: &mut PhysicsWorld,
    x: f32,
    y: f32,
    angle: f32,
    hx: f32,
    hy: f32,
    fixed: bool,
) -> RigidBodyHandle {
    let builder = if fixed {
        RigidBodyBuilder::fixed()
    } else {
        RigidBodyBuilder::dynamic()
    };
    let body = physics.bodies.insert(
        builder
            .translation(Vector::new(x, y))
            .rotation(angle)
            .linear_damping(4.0)
            .angular_damping(4.0)
            .can_sleep(false),
    );
    physics.colliders.insert_with_parent(
        ColliderBuilder::cuboid(hx, hy).density(1.0).friction(0.0),
        body,
        &mut physics.bodies,
    );
    body
}

fn motor(anchor1: Vector, anchor2: Vector, limits: [f32; 2]) -> RevoluteJointBuilder {
    RevoluteJointBuilder::new()
        .local_anchor1(anchor1)
        .local_anchor2(anchor2)
        .limits(limits)
        .motor_velocity(0.0, MOTOR_GAIN)
        .motor_max_force(MOTOR_MAX_FORCE)
        .contacts_enabled(false)
}

/// Segment centres and angles `(x, y, angle)` of a Snake with the first segment pointing along
/// `heading` and each joint bent by `bends`, centred on the origin (the mean of the centres).
pub fn snake_layout(heading: f32, bends: &[f32; JOINTS], length: f32) -> [(f32, f32, f32); PARTS] {
    let mut angles = [heading; PARTS];
    for i in 1..PARTS {
        angles[i] = angles[i - 1] + bends[i - 1];
    }
    let mut centres = [(0.0f32, 0.0f32); PARTS];
    let (mut jx, mut jy) = (0.0f32, 0.0f32);
    for (centre, angle) in centres.iter_mut().zip(&angles) {
        let (s, c) = angle.sin_cos();
        *centre = (jx + c * length / 2.0, jy + s * length / 2.0);
        jx += c * length;
        jy += s * length;
    }
    let mx = centres.iter().map(|c| c.0).sum::<f32>() / PARTS as f32;
    let my = centres.iter().map(|c| c.1).sum::<f32>() / PARTS as f32;
    std::array::from_fn(|i| (centres[i].0 - mx, centres[i].1 - my, angles[i]))
}

fn build_snake(
    physics: &mut PhysicsWorld,
    rng: &mut StdRng,
) -> ([RigidBodyHandle; PARTS], [ImpulseJointHandle; JOINTS]) {
    use std::f32::consts::PI;
    let limit = 0.85 * PI;
    // A random heading and bends, laid out head to tail, then centred in the arena.
    let heading = rng.random_range(-PI..PI);
    let bends: [f32; JOINTS] = std::array::from_fn(|_| rng.random_range(-0.6..0.6));
    let layout = snake_layout(heading, &bends, SEGMENT_LENGTH);
    let (ox, oy) = (rng.random_range(-0.4..0.4), rng.random_range(-0.4..0.4));
    let centres: [(f32, f32); PARTS] =
        std::array::from_fn(|i| (layout[i].0 + ox, layout[i].1 + oy));
    let angles: [f32; PARTS] = std::array::from_fn(|i| layout[i].2);
    let bodies: [RigidBodyHandle; PARTS] = std::array::from_fn(|i| {
        part_body(
            physics,
            centres[i].0,
            centres[i].1,
            angles[i],
            SEGMENT_LENGTH / 2.0,
            SEGMENT_WIDTH / 2.0,
            false,
        )
    });
    let h = SEGMENT_LENGTH / 2.0;
    let joints = std::array::from_fn(|j| {
        let joint = motor(Vector::new(h, 0.0), Vector::new(-h, 0.0), [-limit, limit]);
        physics
            .impulse_joints
            .insert(bodies[j], bodies[j + 1], joint, true)
    });
    (bodies, joints)
}

fn build_octopus(
    physics: &mut PhysicsWorld,
    rng: &mut StdRng,
) -> ([RigidBodyHandle; PARTS], [ImpulseJointHandle; JOINTS]) {
    use std::f32::consts::{FRAC_PI_2, PI};
    let hull = part_body(
        physics,
        0.0,
        0.0,
        0.0,
        HULL_SIDE / 2.0,
        HULL_SIDE / 2.0,
        true,
    );
    let mut bodies = [hull; PARTS];
    let mut joints = Vec::with_capacity(JOINTS);
    for arm in 0..JOINTS {
        // Arms leave the middle of each side, bent by a random angle around the attachment.
        let side = arm as f32 * FRAC_PI_2;
        let bend = rng.random_range(-0.8..0.8);
        let angle = side + bend;
        let (ss, sc) = side.sin_cos();
        let (s, c) = angle.sin_cos();
        let attach = Vector::new(sc * HULL_SIDE / 2.0, ss * HULL_SIDE / 2.0);
        let h = SEGMENT_LENGTH / 2.0;
        let body = part_body(
            physics,
            attach.x + c * h,
            attach.y + s * h,
            angle,
            h,
            SEGMENT_WIDTH / 2.0,
            false,
        );
        bodies[arm + 1] = body;
        // The joint angle is the arm's rotation relative to the hull: limits sit around "straight out".
        let lim = 0.6 * PI;
        let joint = motor(attach, Vector::new(-h, 0.0), [side - lim, side + lim]);
        joints.push(physics.impulse_joints.insert(hull, body, joint, true));
    }
    (bodies, joints.try_into().expect("four arms"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn idle() -> ([f32; JOINTS], [[f32; 3]; PARTS]) {
        ([0.0; JOINTS], [[0.0; 3]; PARTS])
    }

    #[test]
    fn same_seed_same_trajectory() {
        for robot in [Robot::Snake, Robot::Octopus] {
            let mut a = World::seeded(robot, 7);
            let mut b = World::seeded(robot, 7);
            for k in 0..30 {
                let s = (k as f32 * 0.3).sin();
                let speeds = [s, -s, 0.5, 1.0];
                let deltas = [[s, 0.1, -0.2]; PARTS];
                a.step(&speeds, &deltas);
                b.step(&speeds, &deltas);
            }
            assert_eq!(a.parts(), b.parts(), "{robot:?}");
            assert_ne!(
                World::seeded(robot, 8).parts(),
                World::seeded(robot, 7).parts()
            );
        }
    }

    #[test]
    fn snake_segments_stay_joined() {
        let mut w = World::seeded(Robot::Snake, 3);
        for _ in 0..30 {
            w.step(&[1.0, -1.0, 1.0, -1.0], &idle().1);
        }
        let p = w.parts();
        for j in 0..JOINTS {
            let (sa, ca) = p[j].angle.sin_cos();
            let (sb, cb) = p[j + 1].angle.sin_cos();
            let end = (p[j].x + ca * 0.5, p[j].y + sa * 0.5);
            let start = (p[j + 1].x - cb * 0.5, p[j + 1].y - sb * 0.5);
            let gap = ((end.0 - start.0).powi(2) + (end.1 - start.1).powi(2)).sqrt();
            assert!(gap < 0.05, "joint {j} opened by {gap}");
        }
        for part in p {
            assert!(
                part.x.abs() < ARENA && part.y.abs() < ARENA,
                "{part:?} left the arena"
            );
        }
    }

    #[test]
    fn each_motor_bends_its_own_joint() {
        for robot in [Robot::Snake, Robot::Octopus] {
            for j in 0..JOINTS {
                let mut w = World::seeded(robot, 1);
                let before = w.joint_angles();
                let mut speeds = [0.0; JOINTS];
                speeds[j] = 1.0;
                for _ in 0..6 {
                    w.step(&speeds, &idle().1);
                }
                let after = w.joint_angles();
                let moved: Vec<f32> = (0..JOINTS)
                    .map(|k| wrap_angle(after[k] - before[k]))
                    .collect();
                // 6 steps at full speed ask for 1.2 rad. The other motors hold their joints against the
                // reaction (velocity motors, so they give a little as the free-floating chain turns).
                assert!(
                    moved[j] > 0.6,
                    "{robot:?} joint {j} moved only {}",
                    moved[j]
                );
                for (k, m) in moved.iter().enumerate().filter(|&(k, _)| k != j) {
                    assert!(
                        m.abs() < moved[j] / 2.0,
                        "{robot:?} joint {k} moved {m} while {j} moved {}",
                        moved[j]
                    );
                }
            }
        }
    }

    #[test]
    fn color_deltas_are_clipped_per_step_and_in_range() {
        let mut w = World::seeded(Robot::Snake, 2);
        let before = w.parts()[1].color;
        w.step(&[0.0; JOINTS], &[[5.0, -5.0, 0.5]; PARTS]);
        let after = w.parts()[1].color;
        assert!((after[0] - (before[0] + 10.0).min(255.0)).abs() < 1e-4);
        assert!((after[1] - (before[1] - 10.0).max(0.0)).abs() < 1e-4);
        assert!((after[2] - (before[2] + 5.0).min(255.0)).abs() < 1e-4);
        for _ in 0..40 {
            w.step(&[0.0; JOINTS], &[[1.0, -1.0, 1.0]; PARTS]);
        }
        assert_eq!(w.parts()[3].color, [255.0, 0.0, 255.0]);
    }

    #[test]
    fn octopus_hull_is_fixed_and_red() {
        let mut w = World::seeded(Robot::Octopus, 4);
        for _ in 0..20 {
            w.step(&[1.0, -1.0, 1.0, -1.0], &[[1.0, 1.0, 1.0]; PARTS]);
        }
        let hull = w.parts()[0];
        assert_eq!(hull.color, HULL_COLOR);
        assert!(hull.x.abs() < 1e-4 && hull.y.abs() < 1e-4 && hull.angle.abs() < 1e-4);
        assert_eq!(hull.length, HULL_SIDE);
    }

    #[test]
    fn angles_wrap() {
        use std::f32::consts::PI;
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-6);
        assert!((wrap_angle(2.0 * PI + 0.25) - 0.25).abs() < 1e-5);
    }
}
