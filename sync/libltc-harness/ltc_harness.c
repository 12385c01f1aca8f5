/*
 * ltc_harness: a small CLI around libltc, used by flexrec-sync's interoperability tests and by
 * `flexrec bench ltc` as the reference encoder/decoder.
 *
 *   ltc_harness encode --rate HZ --fps FPS --start HH:MM:SS:FF --frames N
 *                      [--user-bits U] [--filter RISE_US] [--volume DBFS] OUT.f32
 *       Encodes N frames with libltc's encoder and writes raw little-endian float32 mono
 *       (libltc's unsigned 8-bit output mapped as (v - 128) / 128). Prints one JSON line
 *       {"samples":..,"samples_per_frame":..}.
 *
 *   ltc_harness decode --rate HZ --fps FPS [--chunk N] IN.f32
 *       Decodes raw float32 mono with libltc's decoder; prints one JSON line per frame and a
 *       final {"done":true,...} line with the decode wall time.
 *
 * FPS is 24, 25, 29.97 (drop-frame) or 30. Build: cc -O2 ltc_harness.c -lltc -lm
 */
#include <ltc.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

static void usage(void) {
	fprintf(stderr, "usage: ltc_harness encode|decode --rate HZ --fps FPS ... FILE\n");
	exit(2);
}

static enum LTC_TV_STANDARD standard_for(double fps) {
	if (fabs(fps - 25.0) < 0.01) return LTC_TV_625_50;
	if (fabs(fps - 24.0) < 0.01) return LTC_TV_FILM_24;
	return LTC_TV_525_60;
}

static double exact_fps(double fps) {
	return fabs(fps - 29.97) < 0.01 ? 30000.0 / 1001.0 : fps;
}

static double now_s(void) {
	struct timespec ts;
	clock_gettime(CLOCK_MONOTONIC, &ts);
	return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static int encode(int argc, char **argv) {
	double rate = 48000, fps = 30, filter = -1, volume = 1;
	long frames = 100;
	unsigned long user_bits = 0;
	int hh = 0, mm = 0, ss = 0, ff = 0;
	const char *out = NULL;
	for (int i = 2; i < argc; i++) {
		if (!strcmp(argv[i], "--rate") && i + 1 < argc) rate = atof(argv[++i]);
		else if (!strcmp(argv[i], "--fps") && i + 1 < argc) fps = atof(argv[++i]);
		else if (!strcmp(argv[i], "--frames") && i + 1 < argc) frames = atol(argv[++i]);
		else if (!strcmp(argv[i], "--user-bits") && i + 1 < argc) user_bits = strtoul(argv[++i], NULL, 0);
		else if (!strcmp(argv[i], "--filter") && i + 1 < argc) filter = atof(argv[++i]);
		else if (!strcmp(argv[i], "--volume") && i + 1 < argc) volume = atof(argv[++i]);
		else if (!strcmp(argv[i], "--start") && i + 1 < argc) {
			if (sscanf(argv[++i], "%d:%d:%d%*[:;.]%d", &hh, &mm, &ss, &ff) != 4) usage();
		} else if (argv[i][0] != '-') out = argv[i];
		else usage();
	}
	if (!out || frames <= 0) usage();
	FILE *f = fopen(out, "wb");
	if (!f) { perror(out); return 1; }
	const enum LTC_TV_STANDARD std = standard_for(fps);
	LTCEncoder *e = ltc_encoder_create(rate, exact_fps(fps), std, 0);
	if (!e) { fprintf(stderr, "ltc_encoder_create failed\n"); return 1; }
	if (filter >= 0) ltc_encoder_set_filter(e, filter);
	if (volume <= 0) ltc_encoder_set_volume(e, volume);
	SMPTETimecode st;
	memset(&st, 0, sizeof(st));
	strcpy(st.timezone, "+0000");
	st.hours = hh; st.mins = mm; st.secs = ss; st.frame = ff;
	ltc_encoder_set_timecode(e, &st);
	ltc_encoder_set_user_bits(e, user_bits);
	LTCFrame lf;
	ltc_encoder_get_frame(e, &lf);
	ltc_frame_set_parity(&lf, std);
	ltc_encoder_set_frame(e, &lf);
	long total = 0;
	for (long k = 0; k < frames; k++) {
		ltc_encoder_encode_frame(e);
		ltcsnd_sample_t *buf;
		int n = ltc_encoder_get_bufferptr(e, &buf, 1);
		for (int i = 0; i < n; i++) {
			float v = (buf[i] - 128.0f) / 128.0f;
			fwrite(&v, sizeof(v), 1, f);
		}
		total += n;
		ltc_encoder_inc_timecode(e);
	}
	fclose(f);
	printf("{\"samples\":%ld,\"samples_per_frame\":%.9f}\n", total, rate / exact_fps(fps));
	ltc_encoder_free(e);
	return 0;
}

static int decode(int argc, char **argv) {
	double rate = 48000, fps = 30;
	long chunk = 1024;
	const char *in = NULL;
	for (int i = 2; i < argc; i++) {
		if (!strcmp(argv[i], "--rate") && i + 1 < argc) rate = atof(argv[++i]);
		else if (!strcmp(argv[i], "--fps") && i + 1 < argc) fps = atof(argv[++i]);
		else if (!strcmp(argv[i], "--chunk") && i + 1 < argc) chunk = atol(argv[++i]);
		else if (argv[i][0] != '-') in = argv[i];
		else usage();
	}
	if (!in || chunk <= 0) usage();
	FILE *f = fopen(in, "rb");
	if (!f) { perror(in); return 1; }
	fseek(f, 0, SEEK_END);
	long bytes = ftell(f);
	fseek(f, 0, SEEK_SET);
	long n = bytes / (long)sizeof(float);
	float *audio = malloc(sizeof(float) * (n > 0 ? n : 1));
	if (!audio || fread(audio, sizeof(float), n, f) != (size_t)n) { fprintf(stderr, "read failed\n"); return 1; }
	fclose(f);
	LTCDecoder *d = ltc_decoder_create((int)(rate / exact_fps(fps)), 256);
	const enum LTC_TV_STANDARD std = standard_for(fps);
	(void)std;
	LTCFrameExt fr;
	long frames = 0;
	double busy = 0;
	for (long pos = 0; pos < n; pos += chunk) {
		long len = (pos + chunk <= n) ? chunk : n - pos;
		double t0 = now_s();
		ltc_decoder_write_float(d, audio + pos, len, pos);
		busy += now_s() - t0;
		while (ltc_decoder_read(d, &fr)) {
			SMPTETimecode st;
			ltc_frame_to_time(&st, &fr.ltc, 0);
			printf("{\"hours\":%d,\"minutes\":%d,\"seconds\":%d,\"frames\":%d,"
			       "\"drop_frame\":%d,\"color_frame\":%d,\"user_bits\":%lu,"
			       "\"bit27\":%d,\"bit43\":%d,\"bit58\":%d,\"bit59\":%d,"
			       "\"off_start\":%lld,\"off_end\":%lld,\"reverse\":%d,\"volume_dbfs\":%.2f}\n",
			       st.hours, st.mins, st.secs, st.frame, fr.ltc.dfbit, fr.ltc.col_frame,
			       ltc_frame_get_user_bits(&fr.ltc), fr.ltc.biphase_mark_phase_correction,
			       fr.ltc.binary_group_flag_bit0, fr.ltc.binary_group_flag_bit1,
			       fr.ltc.binary_group_flag_bit2, (long long)fr.off_start, (long long)fr.off_end,
			       fr.reverse, fr.volume);
			frames++;
		}
	}
	printf("{\"done\":true,\"samples\":%ld,\"frames\":%ld,\"decode_seconds\":%.6f}\n", n, frames, busy);
	ltc_decoder_free(d);
	free(audio);
	return 0;
}

int main(int argc, char **argv) {
	if (argc < 2) usage();
	if (!strcmp(argv[1], "encode")) return encode(argc, argv);
	if (!strcmp(argv[1], "decode")) return decode(argc, argv);
	usage();
	return 2;
}
