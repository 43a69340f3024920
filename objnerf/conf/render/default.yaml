defaults: [default_schema, _self_]
width: 640
height: 480
samples: 16
threads: 0           # 0: every core
texture_size: 1024   # pixels per side of each procedural texture
# A real RGB camera's imperfections on the colour images, train and test (objnerf/render/sensor.py);
# depth, instance maps and amodal truth stay ideal. Off by default; the constrained experiment
# turns it on. The figures are the Intel RealSense D435's RGB camera where published (D435
# datasheet, as quoted in FRAMOS' D435e manual: OmniVision OV2740, 1920 x 1080, rolling shutter,
# f/2.0, 1.88 mm lens, 69.4 x 42.5 degrees; 1920 x 1080 at 30 fps in rs-enumerate-devices
# listings), else a named stand-in or an assumption, said so.
realistic: false
sensor:
  # Assumed: the RGB exposure is set in 100 us units, 1..10000 (librealsense issue #8243), the
  # manual default is 312 = 31.2 ms (issue #2021) and 30 fps caps it at 33 ms; auto-exposure in
  # a lit room picks less: 156 = 15.6 ms, a value users report the RGB sensor taking (#11228).
  exposure_ms: 15.6
  # Assumed: a robot arm sweeping its wrist camera slowly for a scan; the constrained path
  # (1.33 m) then takes 13 s, and the camera moves 1.6 mm during an exposure.
  camera_speed: 0.1      # m/s
  blur_samples: 5        # ours: warped copies averaged per exposure, 1 px apart at 4 px of blur
  # Assumed: auto-exposure re-adjusting as the view changes, about 7 % frame to frame.
  exposure_sigma_stops: 0.1
  # Assumed: a cos^4 falloff at 30 % strength, what lens-shading correction in the D435's
  # discrete ISP leaves (a corner of our 60-degree 4:3 view keeps 83 %).
  vignetting: 0.3
  # No full well or read noise is published for the OV2740. Its pixel is 1.4 um (D435 datasheet:
  # 1920 px over a 1.88 mm lens' 69.4-degree view is 2.6 mm, 1.36 um a pixel), so the figures are
  # those of OmniVision's OV5647, also a 1.4 um BSI pixel (its datasheet, as quoted in OptArc's
  # AF51 camera guide): well capacity 4.3 ke-, SNR 36 dB (= 20 log10 sqrt(4300): shot noise at
  # full well), dynamic range 68 dB, hence read noise 4300 / 10^(68/20) = 1.7 e-.
  full_well: 4300        # electrons
  read_noise: 1.7        # electrons
  # The OV2740's active pixels (D435 datasheet). A smaller render is the camera's image scaled
  # down, as the D435 does for its 640 x 480 mode: each render pixel averages that many sensor
  # pixels' noise (sensor.pixel_binning: 5 at 640 x 480, 20 at 320 x 240).
  native_width: 1920
  native_height: 1080
  # Assumed from a photon budget, reading a render value of 1.0 as a white surface: an office at
  # 500 lux (EN 12464-1), f/2.0 (D435 datasheet), 90 % lens transmission, 15.6 ms, a 1.4 um pixel,
  # about 40 % quantum efficiency behind the colour filter: 500 * 0.9 / (4 * 2^2) = 28 lux on the
  # sensor, 28 * 4.1e15 photons/(s m^2 lux) * (1.4 um)^2 * 15.6 ms = 3500 photons, 1400 e-
  # at full scale, 4300 / 1400 = 3.
  analog_gain: 3.0
  # The D435 streams RGB uncompressed (RGB8/YUYV over USB 3); 1..100 adds JPEG at that quality
  # (e.g. ROS' compressed image transport), 0 leaves it off. PNGs are written either way.
  jpeg_quality: 0
