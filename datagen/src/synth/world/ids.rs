//! The raw SemanticKITTI ids the generator labels with (what `labels/*.label` files hold, before the
//! learning map).

pub const CAR: u16 = 10;
pub const BICYCLE: u16 = 11;
pub const MOTORCYCLE: u16 = 15;
pub const TRUCK: u16 = 18;
pub const OTHER_VEHICLE: u16 = 20;
pub const PERSON: u16 = 30;
pub const BICYCLIST: u16 = 31;
pub const MOTORCYCLIST: u16 = 32;
pub const ROAD: u16 = 40;
pub const PARKING: u16 = 44;
pub const SIDEWALK: u16 = 48;
pub const OTHER_GROUND: u16 = 49;
pub const BUILDING: u16 = 50;
pub const FENCE: u16 = 51;
pub const LANE_MARKING: u16 = 60;
pub const VEGETATION: u16 = 70;
pub const TRUNK: u16 = 71;
pub const TERRAIN: u16 = 72;
pub const POLE: u16 = 80;
pub const TRAFFIC_SIGN: u16 = 81;
pub const MOVING_CAR: u16 = 252;
pub const MOVING_BICYCLIST: u16 = 253;
pub const MOVING_PERSON: u16 = 254;
pub const MOVING_MOTORCYCLIST: u16 = 255;
pub const MOVING_BUS: u16 = 257;
pub const MOVING_TRUCK: u16 = 258;
