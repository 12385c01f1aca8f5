//! SMPTE 12M linear timecode: frame layout, encoder, streaming decoder, the LTC reader device
//! logic, WAV I/O and the libltc reference harness driver.

pub mod decoder;
pub mod encoder;
pub mod frame;
pub mod libltc;
pub mod reader;
pub mod wav;

pub use decoder::{DecodedFrame, DecoderOptions, DecoderStats, LtcDecoder, decode_all};
pub use encoder::{
    AnalogModel, EncodedFrame, EncoderOptions, LtcEncoder, encode_duration, f32_to_i16,
};
pub use frame::{LTC_BITS, LtcFrame};
pub use reader::{AudioBuffer, LtcReader, ReaderOptions, TimecodeSample};
