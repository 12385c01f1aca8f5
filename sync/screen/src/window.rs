//! The screen's window and event loop: one present per refresh slot, each showing the LTC value
//! at its slot's instant plus the display latency.

use std::num::NonZeroU32;
use std::rc::Rc;
use std::time::{Duration, Instant};

use flexrec_schemas::sync_screen::{ScreenParams, ShownValue};
use winit::application::ApplicationHandler;
use winit::dpi::PhysicalSize;
use winit::event::{ElementState, WindowEvent};
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::keyboard::{Key, NamedKey};
use winit::window::{Fullscreen, Window, WindowId};

use crate::pacing::{RefreshClock, refresh_phase_ms};
use crate::render::{Renderer, ScreenRegion};
use crate::source::{SourceSnapshot, SourceState, TimeSource, TimeSourceSpec};
use crate::{Result, ScreenError, host_now_ns};

/// Refresh rate assumed when the display reports none, Hz.
const FALLBACK_REFRESH_HZ: f64 = 60.0;
/// Least time before a slot at which its frame is drawn, ns; the lead grows to twice the
/// measured drawing time (a large full-screen window), up to 80% of the refresh period.
const MIN_DRAW_LEAD_NS: i64 = 2_000_000;
/// Frames between updates of the status text.
const STATUS_EVERY: u64 = 8;

/// Options of [`run`].
#[derive(Debug, Clone, PartialEq)]
pub struct ScreenOptions {
    source: TimeSourceSpec,
    windowed: Option<(u32, u32)>,
    refresh_hz: Option<f64>,
    latency_ms: f64,
    duration: Option<Duration>,
}

impl ScreenOptions {
    /// A screen driven by `source`; the other options at their defaults.
    pub fn new(source: TimeSourceSpec) -> Self {
        ScreenOptions {
            source,
            windowed: None,
            refresh_hz: None,
            latency_ms: 0.0,
            duration: None,
        }
    }
    /// A window of `width x height` pixels instead of full screen. Default: full screen on the
    /// primary monitor.
    pub fn windowed(mut self, size: Option<(u32, u32)>) -> Self {
        self.windowed = size;
        self
    }
    /// The display's refresh rate, Hz. Default `None`: the monitor's reported rate (60 Hz when
    /// it reports none).
    pub fn refresh_hz(mut self, hz: Option<f64>) -> Self {
        self.refresh_hz = hz;
        self
    }
    /// The display's frame-buffer-to-photon latency added to each present instant, ms.
    /// Default 0.
    pub fn latency_ms(mut self, ms: f64) -> Self {
        self.latency_ms = ms;
        self
    }
    /// Close the window after this long. Default `None`: run until closed (window close,
    /// Escape or `q`).
    pub fn duration(mut self, d: Option<Duration>) -> Self {
        self.duration = d;
        self
    }

    fn validate(&self) -> Result<()> {
        let bad = |field, value: String, reason: &str| ScreenError::InvalidOption {
            field,
            value,
            reason: reason.into(),
        };
        if let Some(hz) = self.refresh_hz
            && !(hz.is_finite() && (1.0..=1000.0).contains(&hz))
        {
            return Err(bad(
                "refresh_hz",
                hz.to_string(),
                "must be within 1..=1000 Hz",
            ));
        }
        if !(self.latency_ms.is_finite() && self.latency_ms.abs() <= 1000.0) {
            return Err(bad(
                "latency_ms",
                self.latency_ms.to_string(),
                "must be within +-1000 ms",
            ));
        }
        if let Some((w, h)) = self.windowed
            && (w < 64 || h < 64 || w > 16384 || h > 16384)
        {
            return Err(bad(
                "windowed",
                format!("{w}x{h}"),
                "each side must be within 64..=16384 pixels",
            ));
        }
        Ok(())
    }
}

/// What the screen runs with, handed to the caller once the window is up.
#[derive(Debug, Clone, PartialEq)]
pub struct ScreenStarted {
    /// The parameters a recording should carry.
    pub params: ScreenParams,
    /// Where the refresh rate came from (`"--refresh-hz"`, `"the monitor"`, ...).
    pub refresh_from: String,
    /// The layout of the window.
    pub region: ScreenRegion,
}

/// What a run measured, returned when the window closes.
#[derive(Debug, Clone, PartialEq)]
pub struct ScreenSummary {
    /// Refreshes presented.
    pub presented: u64,
    /// Refresh slots dropped.
    pub dropped: u64,
    /// Mean measured interval between presents, ms.
    pub interval_ms: Option<f64>,
}

/// Opens the window and shows the screen until it is closed (or `duration` passes); calls
/// `on_start` once the window and its parameters are known.
pub fn run(opts: &ScreenOptions, on_start: impl FnMut(&ScreenStarted)) -> Result<ScreenSummary> {
    opts.validate()?;
    let source = TimeSource::start(&opts.source)?;
    let event_loop = EventLoop::new().map_err(|e| ScreenError::Window {
        reason: format!("cannot open the display: {e}"),
    })?;
    let mut app = App {
        opts: opts.clone(),
        source,
        on_start: Box::new(on_start),
        started_at: Instant::now(),
        gfx: None,
        error: None,
    };
    event_loop
        .run_app(&mut app)
        .map_err(|e| ScreenError::Window {
            reason: format!("event loop: {e}"),
        })?;
    if let Some(e) = app.error {
        return Err(e);
    }
    let stats = app.gfx.as_ref().map(|g| g.clock.stats());
    Ok(ScreenSummary {
        presented: stats.map_or(0, |s| s.presented),
        dropped: stats.map_or(0, |s| s.dropped),
        interval_ms: stats.and_then(|s| s.interval_ms),
    })
}

struct Gfx {
    surface: softbuffer::Surface<Rc<Window>, Rc<Window>>,
    renderer: Renderer,
    clock: RefreshClock,
    params: ScreenParams,
    status: String,
    /// The slot to present next, host ns.
    pending: Option<i64>,
    /// Smoothed time from starting a frame to its slot's sleep, ns (drawing and the buffer).
    draw_ns: f64,
}

struct App<'a> {
    opts: ScreenOptions,
    source: TimeSource,
    on_start: Box<dyn FnMut(&ScreenStarted) + 'a>,
    started_at: Instant,
    gfx: Option<Gfx>,
    error: Option<ScreenError>,
}

impl App<'_> {
    fn fail(&mut self, event_loop: &ActiveEventLoop, e: ScreenError) {
        tracing::error!("{e}");
        self.error = Some(e);
        event_loop.exit();
    }

    fn open(&mut self, event_loop: &ActiveEventLoop) -> Result<Gfx> {
        let win_err = |what: &str, e: &dyn std::fmt::Display| ScreenError::Window {
            reason: format!("{what}: {e}"),
        };
        let mut attrs = Window::default_attributes().with_title("flexrec sync screen");
        attrs = match self.opts.windowed {
            Some((w, h)) => attrs
                .with_inner_size(PhysicalSize::new(w, h))
                .with_resizable(false),
            None => {
                // Sized and placed as the monitor too: without a window manager to honour the
                // full-screen request, that is what makes the window cover the display.
                let monitor = event_loop.primary_monitor();
                let attrs = attrs.with_fullscreen(Some(Fullscreen::Borderless(monitor.clone())));
                match monitor {
                    Some(m) => attrs
                        .with_inner_size(m.size())
                        .with_position(m.position())
                        .with_decorations(false),
                    None => attrs,
                }
            }
        };
        let window = Rc::new(
            event_loop
                .create_window(attrs)
                .map_err(|e| win_err("creating the window", &e))?,
        );
        let context =
            softbuffer::Context::new(window.clone()).map_err(|e| win_err("softbuffer", &e))?;
        let surface = softbuffer::Surface::new(&context, window.clone())
            .map_err(|e| win_err("softbuffer surface", &e))?;
        let monitor_hz = window
            .current_monitor()
            .or_else(|| event_loop.primary_monitor())
            .and_then(|m| m.refresh_rate_millihertz())
            .filter(|&mhz| mhz > 0)
            .map(|mhz| f64::from(mhz) / 1000.0);
        let (refresh_hz, refresh_from) = match (self.opts.refresh_hz, monitor_hz) {
            (Some(hz), _) => (hz, "--refresh-hz".to_string()),
            (None, Some(hz)) => (hz, "the monitor".to_string()),
            (None, None) => {
                tracing::warn!(
                    "the display reports no refresh rate; assuming {FALLBACK_REFRESH_HZ} Hz (set --refresh-hz)"
                );
                (
                    FALLBACK_REFRESH_HZ,
                    "the fallback (no rate reported)".to_string(),
                )
            }
        };
        let params = ScreenParams {
            marker_rate_hz: ScreenParams::marker_rate_for_refresh(refresh_hz),
            marker_cells: flexrec_schemas::sync_screen::MARKER_CELLS,
            refresh_hz,
            predicted_latency_ms: self.opts.latency_ms,
            display_clock_tolerance_ppm: flexrec_schemas::sync_screen::FREE_RUNNING_TOLERANCE_PPM,
        };
        let size = window.inner_size();
        let (w, h) = match self.opts.windowed {
            // Without a window manager the requested size is what the window gets.
            Some((w, h)) if size.width == 0 || size.height == 0 => (w, h),
            _ => (size.width, size.height),
        };
        let mut gfx = Gfx {
            surface,
            renderer: Renderer::new(ScreenRegion::for_window(w as usize, h as usize)),
            clock: RefreshClock::new(refresh_hz, host_now_ns()),
            params,
            status: String::new(),
            pending: None,
            draw_ns: 0.0,
        };
        resize(&mut gfx, w, h)?;
        (self.on_start)(&ScreenStarted {
            params,
            refresh_from,
            region: *gfx.renderer.region(),
        });
        Ok(gfx)
    }
}

fn resize(gfx: &mut Gfx, w: u32, h: u32) -> Result<()> {
    let (Some(nw), Some(nh)) = (NonZeroU32::new(w), NonZeroU32::new(h)) else {
        return Ok(());
    };
    gfx.surface
        .resize(nw, nh)
        .map_err(|e| ScreenError::Window {
            reason: format!("resizing the surface to {w}x{h}: {e}"),
        })?;
    if gfx.renderer.region().window != (w as usize, h as usize) {
        gfx.renderer = Renderer::new(ScreenRegion::for_window(w as usize, h as usize));
        tracing::info!(
            "window {w}x{h}: screen region {}",
            gfx.renderer.region().corners_arg()
        );
    }
    gfx.pending = None;
    Ok(())
}

/// The status line: measured refresh, phase, drops and the time source.
fn status_line(
    gfx: &Gfx,
    source_name: &str,
    snap: &SourceSnapshot,
    phase_ms: Option<f64>,
) -> String {
    let s = gfx.clock.stats();
    let ms = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    let state = match &snap.state {
        SourceState::Waiting => "waiting for LTC".to_string(),
        SourceState::Locked => "locked".to_string(),
        SourceState::Ended => "ended, extrapolating".to_string(),
        SourceState::Failed(r) => format!("failed ({r})"),
    };
    let fit = snap
        .mapping
        .map(|m| format!(" fit rms {:.3} ms", m.status.residual_rms_ns / 1e6))
        .unwrap_or_default();
    let last = snap
        .last_frame
        .map(|(tc, _)| format!(" {tc}"))
        .unwrap_or_default();
    format!(
        "refresh {} ms (set {:.3}) jitter {} phase {} late {} dropped {}\nmarker {} Hz latency {:+.1} ms | {source_name}: {state}{last}{fit}",
        ms(s.interval_ms),
        s.period_ms,
        ms(s.jitter_ms),
        ms(phase_ms),
        ms(s.late_ms),
        s.dropped,
        gfx.params.marker_rate_hz,
        gfx.params.predicted_latency_ms,
    )
}

fn sleep_until_host(t_ns: i64) {
    let wait = t_ns - host_now_ns();
    if wait > 0 {
        std::thread::sleep(Duration::from_nanos(wait as u64));
    }
}

/// Host ns to an `Instant` for the event loop's timer.
fn instant_of_host(t_ns: i64) -> Instant {
    let now = Instant::now();
    let d = t_ns - host_now_ns();
    if d > 0 {
        now + Duration::from_nanos(d as u64)
    } else {
        now
    }
}

impl Gfx {
    /// How long before its slot a frame is started.
    fn draw_lead_ns(&self) -> i64 {
        let cap = (0.8 * self.clock.period_ns()) as i64;
        ((2.0 * self.draw_ns) as i64).clamp(MIN_DRAW_LEAD_NS.min(cap), cap.max(MIN_DRAW_LEAD_NS))
    }
}

impl ApplicationHandler for App<'_> {
    fn resumed(&mut self, event_loop: &ActiveEventLoop) {
        if self.gfx.is_some() {
            return;
        }
        match self.open(event_loop) {
            Ok(g) => self.gfx = Some(g),
            Err(e) => self.fail(event_loop, e),
        }
    }

    fn window_event(&mut self, event_loop: &ActiveEventLoop, _id: WindowId, event: WindowEvent) {
        match event {
            WindowEvent::CloseRequested => event_loop.exit(),
            WindowEvent::KeyboardInput { event, .. }
                if event.state == ElementState::Pressed
                    && (event.logical_key == Key::Named(NamedKey::Escape)
                        || event.logical_key == Key::Character("q".into())) =>
            {
                event_loop.exit()
            }
            WindowEvent::Resized(size) => {
                if let Some(g) = self.gfx.as_mut()
                    && let Err(e) = resize(g, size.width, size.height)
                {
                    self.fail(event_loop, e);
                }
            }
            _ => {}
        }
    }

    fn about_to_wait(&mut self, event_loop: &ActiveEventLoop) {
        if let Some(d) = self.opts.duration
            && self.started_at.elapsed() >= d
        {
            event_loop.exit();
            return;
        }
        let Some(gfx) = self.gfx.as_mut() else {
            return;
        };
        let now = host_now_ns();
        let lead = gfx.draw_lead_ns();
        let slot_ns = match gfx.pending {
            Some(t) => t,
            None => {
                let t = gfx.clock.next_present_ns(now + lead);
                gfx.pending = Some(t);
                t
            }
        };
        if now < slot_ns - lead {
            event_loop.set_control_flow(ControlFlow::WaitUntil(instant_of_host(slot_ns - lead)));
            return;
        }
        // Draw the slot's frame: the LTC at the slot's instant plus the display latency.
        let snap = self.source.snapshot();
        let latency_ns = (gfx.params.predicted_latency_ms * 1e6).round() as i64;
        let ltc = snap.ltc_since_midnight_ns(slot_ns + latency_ns);
        let value = ltc.map(|t| ShownValue::at(t, gfx.params.marker_rate_hz));
        let stats = gfx.clock.stats();
        if stats.presented.is_multiple_of(STATUS_EVERY) {
            let phase = snap
                .ltc_since_midnight_ns(slot_ns)
                .map(|t| refresh_phase_ms(t, gfx.clock.period_ns()));
            gfx.status = status_line(gfx, self.source.name(), &snap, phase);
        }
        let result = (|| -> std::result::Result<(), softbuffer::SoftBufferError> {
            let mut buffer = gfx.surface.buffer_mut()?;
            gfx.renderer.draw(&mut buffer, value.as_ref(), &gfx.status);
            let drawn_ns = (host_now_ns() - now) as f64;
            gfx.draw_ns = if gfx.draw_ns == 0.0 {
                drawn_ns
            } else {
                0.9 * gfx.draw_ns + 0.1 * drawn_ns
            };
            sleep_until_host(slot_ns);
            buffer.present()
        })();
        if let Err(e) = result {
            self.fail(
                event_loop,
                ScreenError::Window {
                    reason: format!("presenting a frame: {e}"),
                },
            );
            return;
        }
        let Some(gfx) = self.gfx.as_mut() else {
            return;
        };
        gfx.clock.presented(host_now_ns());
        let lead = gfx.draw_lead_ns();
        let next = gfx.clock.next_present_ns(host_now_ns() + lead);
        gfx.pending = Some(next);
        event_loop.set_control_flow(ControlFlow::WaitUntil(instant_of_host(next - lead)));
    }
}
