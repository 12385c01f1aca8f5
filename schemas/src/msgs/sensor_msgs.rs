//! `sensor_msgs`: images, camera calibration and point clouds.

use super::std_msgs::Header;
use serde::{Deserialize, Serialize};

/// `sensor_msgs/msg/Image`: an uncompressed image.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Capture instant (mid-exposure) and optical frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding, e.g. `rgb8`, `16UC1` (depth in mm).
    pub encoding: String,
    /// 1 if multi-byte pixels are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// `step * height` bytes.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/msg/CompressedImage`: an encoded image (JPEG, PNG).
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage {
    /// Capture instant (mid-exposure) and optical frame.
    pub header: Header,
    /// `jpeg` or `png`.
    pub format: String,
    /// The encoded image.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// An [`Image`] decoded without copying its pixels: `data` shares the buffer of the payload it
/// was decoded from.
#[derive(Debug, Clone, PartialEq)]
pub struct SharedImage {
    /// Capture instant (mid-exposure) and optical frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding, e.g. `rgb8`, `16UC1` (depth in mm).
    pub encoding: String,
    /// 1 if multi-byte pixels are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// `step * height` bytes.
    pub data: bytes::Bytes,
}

/// A [`CompressedImage`] decoded without copying the encoded image: `data` shares the buffer of
/// the payload it was decoded from.
#[derive(Debug, Clone, PartialEq)]
pub struct SharedCompressedImage {
    /// Capture instant (mid-exposure) and optical frame.
    pub header: Header,
    /// `jpeg` or `png`.
    pub format: String,
    /// The encoded image.
    pub data: bytes::Bytes,
}

/// [`Image`]'s CDR layout with the pixels borrowed.
#[derive(Deserialize)]
struct ImageRef<'a> {
    header: Header,
    height: u32,
    width: u32,
    encoding: String,
    is_bigendian: u8,
    step: u32,
    #[serde(borrow)]
    data: &'a [u8],
}

/// [`CompressedImage`]'s CDR layout with the image borrowed.
#[derive(Deserialize)]
struct CompressedImageRef<'a> {
    header: Header,
    format: String,
    #[serde(borrow)]
    data: &'a [u8],
}

impl SharedImage {
    /// Decodes the CDR `payload` of an [`Image`] (header included).
    pub fn decode(payload: &bytes::Bytes) -> crate::Result<Self> {
        use crate::RosMessage as _;
        let r: ImageRef<'_> = crate::cdr::decode_borrowed(payload, Image::TYPE_NAME)?;
        Ok(Self {
            header: r.header,
            height: r.height,
            width: r.width,
            encoding: r.encoding,
            is_bigendian: r.is_bigendian,
            step: r.step,
            data: payload.slice_ref(r.data),
        })
    }
}

impl SharedCompressedImage {
    /// Decodes the CDR `payload` of a [`CompressedImage`] (header included).
    pub fn decode(payload: &bytes::Bytes) -> crate::Result<Self> {
        use crate::RosMessage as _;
        let r: CompressedImageRef<'_> =
            crate::cdr::decode_borrowed(payload, CompressedImage::TYPE_NAME)?;
        Ok(Self {
            header: r.header,
            format: r.format,
            data: payload.slice_ref(r.data),
        })
    }
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    /// Leftmost column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Whether the ROI is of the rectified image.
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`: intrinsics and distortion of a camera.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Stamp and optical frame.
    pub header: Header,
    /// Image rows.
    pub height: u32,
    /// Image columns.
    pub width: u32,
    /// `plumb_bob` (Brown-Conrady k1, k2, p1, p2, k3) or empty for none.
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsic matrix, row-major 3x3.
    pub k: [f64; 9],
    /// Rectification rotation, row-major 3x3.
    pub r: [f64; 9],
    /// Projection matrix, row-major 3x4.
    pub p: [f64; 12],
    /// Horizontal binning.
    pub binning_x: u32,
    /// Vertical binning.
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}

impl Default for CameraInfo {
    fn default() -> Self {
        Self {
            header: Header::default(),
            height: 0,
            width: 0,
            distortion_model: String::new(),
            d: Vec::new(),
            k: [0.0; 9],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [0.0; 12],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest::default(),
        }
    }
}

/// `sensor_msgs/msg/PointField`: one field of a point-cloud record.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PointField {
    /// Field name (`x`, `y`, `z`, `rgb`, ...).
    pub name: String,
    /// Byte offset within a point.
    pub offset: u32,
    /// One of the `PointField::*` datatype constants.
    pub datatype: u8,
    /// Elements in the field.
    pub count: u32,
}

impl PointField {
    /// Datatype `int8`.
    pub const INT8: u8 = 1;
    /// Datatype `uint8`.
    pub const UINT8: u8 = 2;
    /// Datatype `int16`.
    pub const INT16: u8 = 3;
    /// Datatype `uint16`.
    pub const UINT16: u8 = 4;
    /// Datatype `int32`.
    pub const INT32: u8 = 5;
    /// Datatype `uint32`.
    pub const UINT32: u8 = 6;
    /// Datatype `float32`.
    pub const FLOAT32: u8 = 7;
    /// Datatype `float64`.
    pub const FLOAT64: u8 = 8;
}

/// `sensor_msgs/msg/PointCloud2`: a packed point cloud.
#[cfg_attr(test, derive(proptest_derive::Arbitrary))]
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2 {
    /// Stamp and frame.
    pub header: Header,
    /// Rows (1 for unordered clouds).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// Layout of one point.
    pub fields: Vec<PointField>,
    /// Byte order of the data.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// `row_step * height` bytes.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    /// True if no point is invalid (NaN).
    pub is_dense: bool,
}

super::ros_message!(Image, "sensor_msgs/msg/Image");
super::ros_message!(CompressedImage, "sensor_msgs/msg/CompressedImage");
super::ros_message!(RegionOfInterest, "sensor_msgs/msg/RegionOfInterest");
super::ros_message!(CameraInfo, "sensor_msgs/msg/CameraInfo");
super::ros_message!(PointField, "sensor_msgs/msg/PointField");
super::ros_message!(PointCloud2, "sensor_msgs/msg/PointCloud2");
