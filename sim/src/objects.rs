//! The object library: graspable primitives with semantic names and colours, and the receptacles
//! they go into. Sizes are chosen so that every object fits the gripper's opening (see `scene`).

use serde::Serialize;

/// A named colour. Hues are far apart so that the cameras tell objects apart at 96x96.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Colour {
    Red,
    Blue,
    Green,
    Yellow,
    Orange,
    Purple,
    Pink,
    White,
    Black,
    Cyan,
}

impl Colour {
    pub const ALL: [Colour; 10] = [
        Colour::Red,
        Colour::Blue,
        Colour::Green,
        Colour::Yellow,
        Colour::Orange,
        Colour::Purple,
        Colour::Pink,
        Colour::White,
        Colour::Black,
        Colour::Cyan,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Blue => "blue",
            Colour::Green => "green",
            Colour::Yellow => "yellow",
            Colour::Orange => "orange",
            Colour::Purple => "purple",
            Colour::Pink => "pink",
            Colour::White => "white",
            Colour::Black => "black",
            Colour::Cyan => "cyan",
        }
    }

    pub fn rgb(self) -> [f32; 3] {
        match self {
            Colour::Red => [0.85, 0.10, 0.10],
            Colour::Blue => [0.10, 0.30, 0.90],
            Colour::Green => [0.10, 0.70, 0.20],
            Colour::Yellow => [0.95, 0.85, 0.10],
            Colour::Orange => [1.00, 0.50, 0.00],
            Colour::Purple => [0.55, 0.20, 0.75],
            Colour::Pink => [1.00, 0.45, 0.70],
            Colour::White => [0.95, 0.95, 0.95],
            Colour::Black => [0.08, 0.08, 0.08],
            Colour::Cyan => [0.10, 0.80, 0.85],
        }
    }
}

/// What an object is; decides its shape, size, mass and which receptacle it belongs in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ObjectKind {
    Cup,
    Bowl,
    Plate,
    Fork,
    Spoon,
    Can,
    ChipBag,
    Wrapper,
    CerealBox,
    Bottle,
    Apple,
}

/// Collision/visual shape in MuJoCo's conventions: half sizes for boxes, radius and half height
/// for cylinders and capsules.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Shape {
    Box { half: [f64; 3] },
    Cylinder { radius: f64, half_height: f64 },
    Capsule { radius: f64, half_length: f64 },
    Sphere { radius: f64 },
}

impl Shape {
    /// Half of the object's vertical extent when it rests upright (boxes and capsules lie flat).
    pub fn half_height(&self) -> f64 {
        match *self {
            Shape::Box { half } => half[2],
            Shape::Cylinder { half_height, .. } => half_height,
            Shape::Capsule { radius, .. } => radius,
            Shape::Sphere { radius } => radius,
        }
    }

    /// Half extents (x, y) of the axis-aligned box around the object's footprint when it is
    /// turned by `yaw` about the vertical, for overlap-free layouts.
    pub fn footprint_half(&self, yaw: f64) -> [f64; 2] {
        let (a, b) = match *self {
            Shape::Box { half } => (half[0], half[1]),
            Shape::Cylinder { radius, .. } | Shape::Sphere { radius } => return [radius, radius],
            Shape::Capsule {
                radius,
                half_length,
            } => (radius + half_length, radius),
        };
        let (s, c) = (yaw.sin().abs(), yaw.cos().abs());
        [a * c + b * s, a * s + b * c]
    }
}

/// How far an open finger reaches from the grasp axis, plus a margin: the space an elongated
/// object needs free on both sides of its narrow axis to be picked up.
pub const FINGER_REACH: f64 = 0.078;

impl Shape {
    /// Whether the gripper must close across one particular axis (the narrow one).
    pub fn is_elongated(&self) -> bool {
        match *self {
            Shape::Box { half } => (half[0] - half[1]).abs() > 1e-3,
            Shape::Capsule { .. } => true,
            _ => false,
        }
    }

    /// Like `footprint_half`, with room for the open fingers: across an elongated object's
    /// narrow side, and along x for a round one (the expert grips it along whichever axis is
    /// free, so one free axis is enough).
    pub fn clearance_half(&self, yaw: f64) -> [f64; 2] {
        let (a, b) = match *self {
            Shape::Cylinder { radius, .. } | Shape::Sphere { radius } => {
                return [radius.max(FINGER_REACH), radius]
            }
            Shape::Box { half } if self.is_elongated() => {
                (half[0].max(half[1]), half[0].min(half[1]).max(FINGER_REACH))
            }
            Shape::Capsule {
                radius,
                half_length,
            } => (radius + half_length, FINGER_REACH),
            _ => return self.footprint_half(yaw),
        };
        // The long side of a box is along its local x when half[0] > half[1].
        let yaw = match *self {
            Shape::Box { half } if half[1] > half[0] => yaw + std::f64::consts::FRAC_PI_2,
            _ => yaw,
        };
        let (s, c) = (yaw.sin().abs(), yaw.cos().abs());
        [a * c + b * s, a * s + b * c]
    }
}

impl ObjectKind {
    pub const ALL: [ObjectKind; 11] = [
        ObjectKind::Cup,
        ObjectKind::Bowl,
        ObjectKind::Plate,
        ObjectKind::Fork,
        ObjectKind::Spoon,
        ObjectKind::Can,
        ObjectKind::ChipBag,
        ObjectKind::Wrapper,
        ObjectKind::CerealBox,
        ObjectKind::Bottle,
        ObjectKind::Apple,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ObjectKind::Cup => "cup",
            ObjectKind::Bowl => "bowl",
            ObjectKind::Plate => "plate",
            ObjectKind::Fork => "fork",
            ObjectKind::Spoon => "spoon",
            ObjectKind::Can => "can",
            ObjectKind::ChipBag => "chip bag",
            ObjectKind::Wrapper => "wrapper",
            ObjectKind::CerealBox => "cereal box",
            ObjectKind::Bottle => "bottle",
            ObjectKind::Apple => "apple",
        }
    }

    pub fn shape(self) -> Shape {
        match self {
            ObjectKind::Cup => Shape::Cylinder {
                radius: 0.032,
                half_height: 0.045,
            },
            ObjectKind::Bowl => Shape::Cylinder {
                radius: 0.040,
                half_height: 0.024,
            },
            ObjectKind::Plate => Shape::Cylinder {
                radius: 0.046,
                half_height: 0.011,
            },
            // Cutlery lies flat along x, thin enough to read as cutlery, tall enough to grip.
            ObjectKind::Fork => Shape::Box {
                half: [0.070, 0.011, 0.011],
            },
            ObjectKind::Spoon => Shape::Capsule {
                radius: 0.012,
                half_length: 0.060,
            },
            ObjectKind::Can => Shape::Cylinder {
                radius: 0.030,
                half_height: 0.050,
            },
            ObjectKind::ChipBag => Shape::Box {
                half: [0.045, 0.032, 0.020],
            },
            ObjectKind::Wrapper => Shape::Box {
                half: [0.035, 0.025, 0.010],
            },
            ObjectKind::CerealBox => Shape::Box {
                half: [0.038, 0.025, 0.060],
            },
            ObjectKind::Bottle => Shape::Cylinder {
                radius: 0.027,
                half_height: 0.065,
            },
            ObjectKind::Apple => Shape::Sphere { radius: 0.034 },
        }
    }

    /// Mass in kg: light enough for the gripper's friction grasp, heavy enough to sit still.
    pub fn mass(self) -> f64 {
        match self {
            ObjectKind::Cup | ObjectKind::Bowl | ObjectKind::Plate => 0.12,
            ObjectKind::Fork | ObjectKind::Spoon => 0.04,
            ObjectKind::Can | ObjectKind::Bottle => 0.15,
            ObjectKind::ChipBag | ObjectKind::Wrapper => 0.03,
            ObjectKind::CerealBox | ObjectKind::Apple => 0.10,
        }
    }
}

/// A place objects go: bins and a bag (open boxes with walls), and a flat place mat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReceptacleKind {
    DishBin,
    TrashBin,
    GroceryBag,
    PlaceMat,
    SupplyBin,
}

impl ReceptacleKind {
    pub fn name(self) -> &'static str {
        match self {
            ReceptacleKind::DishBin => "dish bin",
            ReceptacleKind::TrashBin => "trash bin",
            ReceptacleKind::GroceryBag => "bag",
            ReceptacleKind::PlaceMat => "place mat",
            ReceptacleKind::SupplyBin => "supply bin",
        }
    }

    /// Inner half extents (x, y) and wall height; a wall height of 0 is a flat mat.
    pub fn inner_half_and_wall(self) -> ([f64; 2], f64) {
        match self {
            ReceptacleKind::DishBin => ([0.095, 0.095], 0.060),
            ReceptacleKind::TrashBin => ([0.085, 0.085], 0.070),
            ReceptacleKind::GroceryBag => ([0.120, 0.105], 0.110),
            ReceptacleKind::PlaceMat => ([0.140, 0.095], 0.0),
            ReceptacleKind::SupplyBin => ([0.160, 0.140], 0.030),
        }
    }

    pub fn rgb(self) -> [f32; 3] {
        match self {
            ReceptacleKind::DishBin => [0.45, 0.55, 0.65],
            ReceptacleKind::TrashBin => [0.25, 0.30, 0.25],
            ReceptacleKind::GroceryBag => [0.62, 0.45, 0.28],
            ReceptacleKind::PlaceMat => [0.70, 0.82, 0.95],
            ReceptacleKind::SupplyBin => [0.55, 0.50, 0.45],
        }
    }
}
