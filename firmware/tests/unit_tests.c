/* Host-native unit tests of the parser, the settings validation, the tick arithmetic and the scheduler.
 * Built with gcc + ASan/UBSan by `make -C firmware test`; prints nothing on success. */
#define BB_PROTOCOL_TABLES
#include <inttypes.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "bb_num.h"
#include "host_plat.h"

static int failures;
#define CHECK(cond, ...) do { if (!(cond)) { failures++; fprintf(stderr, "%s:%d: FAIL %s: ", __FILE__, __LINE__, #cond); fprintf(stderr, __VA_ARGS__); fputc('\n', stderr); } } while (0)

static bb_cmd_t C;

/* the response line of `line` without its '\n' ("" when it has none) */
static const char *run(const char *line)
{
    static char buf[256], reply[sizeof H_out];
    strncpy(buf, line, sizeof buf - 1);
    buf[sizeof buf - 1] = 0;
    H_out_len = 0;
    H_out[0] = 0;
    uint8_t n = bb_cmd_line(&C, buf);
    strcpy(reply, H_out);
    size_t len = strlen(reply);
    CHECK(n ? (len && reply[len - 1] == '\n' && !memchr(reply, '\n', len - 1)) : !len, "one line for %s: '%s'", line, reply);
    if (len) reply[len - 1] = 0;
    return reply;
}

/* a setting command: silent and no error queued */
static void expect_ok(const char *line)
{
    uint8_t before = C.nerr;
    const char *got = run(line);
    CHECK(!*got && C.nerr == (strstr(line, "*CLS") ? 0 : before), "%s -> '%s', %d errors queued", line, got, C.nerr - before);
}

/* a failing command: no response, its error queued (checked and removed) */
static void expect_err(const char *line, const char *want)
{
    uint8_t before = C.nerr;
    const char *got = run(line);
    CHECK(!*got && C.nerr == before + 1, "%s -> '%s', %d errors queued", line, got, C.nerr - before);
    if (C.nerr != before + 1) return;
    char e[96];
    strcpy(e, run("SYST:ERR?"));   /* the queue was empty before: this is ours */
    CHECK(!strncmp(e, want, strlen(want)), "%s queued '%s', want prefix '%s'", line, e, want);
}

static void expect(const char *line, const char *want)
{
    const char *got = run(line);
    CHECK(!strcmp(got, want), "%s -> '%s', want '%s'", line, got, want);
}

static void expect_prefix(const char *line, const char *want)
{
    const char *got = run(line);
    CHECK(!strncmp(got, want, strlen(want)), "%s -> '%s', want prefix '%s'", line, got, want);
}

static void test_numbers(void)
{
    struct { const char *s; uint8_t unit, mul; int8_t e; uint8_t integral; int rc; int64_t v; } t[] = {
        {"120", BB_U_FREQ, 1, 3, 0, 0, 120000}, {"120Hz", BB_U_FREQ, 1, 3, 0, 0, 120000},
        {"29.97", BB_U_FREQ, 1, 3, 0, 0, 29970}, {"0.1kHz", BB_U_FREQ, 1, 3, 0, 0, 100000},
        {"100e-6", BB_U_TIME, 2, 6, 0, 0, 200}, {"100us", BB_U_TIME, 2, 6, 0, 0, 200},
        {"100 US", BB_U_TIME, 2, 6, 0, 0, 200}, {"2ms", BB_U_TIME, 2, 6, 0, 0, 4000},
        {"2e-3 s", BB_U_TIME, 2, 6, 0, 0, 4000}, {"-3ms", BB_U_TIME, 2, 6, 0, 0, -6000},
        {"100.3us", BB_U_TIME, 2, 6, 0, 0, 201}, {"100.2us", BB_U_TIME, 2, 6, 0, 0, 200},
        {"+.5", BB_U_NONE, 1, 3, 0, 0, 500}, {"0.25", BB_U_NONE, 1, 3, 0, 0, 250},
        {"1000", BB_U_NONE, 1, 0, 1, 0, 1000}, {"1e3", BB_U_NONE, 1, 0, 1, 0, 1000},
        {"1.5", BB_U_NONE, 1, 0, 1, BB_E_ILLEGAL_PARAMETER_VALUE, 0},
        {"abc", BB_U_TIME, 2, 6, 0, BB_E_NUMERIC_DATA_ERROR, 0}, {"", BB_U_TIME, 2, 6, 0, BB_E_NUMERIC_DATA_ERROR, 0},
        {"1e", BB_U_TIME, 2, 6, 0, BB_E_NUMERIC_DATA_ERROR, 0}, {"1.2.3", BB_U_TIME, 2, 6, 0, BB_E_NUMERIC_DATA_ERROR, 0},
        {"10xs", BB_U_TIME, 2, 6, 0, BB_E_INVALID_SUFFIX, 0}, {"10Hz", BB_U_TIME, 2, 6, 0, BB_E_INVALID_SUFFIX, 0},
        {"5s", BB_U_NONE, 1, 0, 0, BB_E_SUFFIX_NOT_ALLOWED, 0}, {"1e999", BB_U_TIME, 2, 6, 0, BB_E_DATA_OUT_OF_RANGE, 0},
        {"1e-999", BB_U_TIME, 2, 6, 0, 0, 0}, {"99999999999999999999999", BB_U_TIME, 2, 6, 0, BB_E_DATA_OUT_OF_RANGE, 0},
        {"0.000000000000000000000000001", BB_U_TIME, 2, 6, 0, 0, 0}, {"1ms x", BB_U_TIME, 2, 6, 0, BB_E_NUMERIC_DATA_ERROR, 0},
    };
    for (size_t i = 0; i < sizeof t / sizeof t[0]; i++) {
        int64_t v = -12345;
        int rc = bb_parse_number(t[i].s, t[i].unit, t[i].mul, t[i].e, t[i].integral, &v);
        CHECK(rc == t[i].rc, "parse '%s' rc %d want %d", t[i].s, rc, t[i].rc);
        if (!rc && !t[i].rc) CHECK(v == t[i].v, "parse '%s' = %" PRId64 " want %" PRId64, t[i].s, v, t[i].v);
    }
    char b[32];
    CHECK(!strcmp(bb_format_ticks(b, 200), "0.0001"), "%s", b);
    CHECK(!strcmp(bb_format_ticks(b, 201), "0.0001005"), "%s", b);
    CHECK(!strcmp(bb_format_ticks(b, -6000), "-0.003"), "%s", b);
    CHECK(!strcmp(bb_format_ticks(b, 0), "0"), "%s", b);
    CHECK(!strcmp(bb_format_ticks(b, 4294967295LL), "2147.4836475"), "%s", b);
    CHECK(!strcmp(bb_format_fixed(b, 120000, 3), "120"), "%s", b);
    CHECK(!strcmp(bb_format_fixed(b, 29970, 3), "29.97"), "%s", b);
    CHECK(!strcmp(bb_format_fixed(b, 1, 3), "0.001"), "%s", b);
    CHECK(!strcmp(bb_format_fixed(b, -222, 0), "-222"), "%s", b);
}

static void test_ticks(void)
{
    bb_settings_t s;
    bb_settings_default(&s);
    s.freq_mhz = 120000;
    bb_settings_derive(&s);
    uint32_t acc = bb_period_acc_init(&s);
    for (int k = 0; k < 30; k++) {
        uint32_t p = bb_period_next(&s, &acc);
        CHECK(p == (k % 3 == 2 ? 16666u : 16667u), "120 Hz frame %d period %u", k, p);
    }
    /* frame k starts at ceil(k * 2e6 / f) ticks exactly, for every integer rate and some fractional ones */
    uint32_t rates[300];
    int n = 0;
    for (uint32_t f = 1; f <= 250; f++) rates[n++] = f * 1000;
    uint32_t extra[] = {29970, 59940, 7500, 1001, 249999, 123456, 33333};
    for (size_t i = 0; i < sizeof extra / sizeof extra[0]; i++) rates[n++] = extra[i];
    for (int i = 0; i < n; i++) {
        s.freq_mhz = rates[i];
        bb_settings_derive(&s);
        acc = bb_period_acc_init(&s);
        uint64_t t = 0;
        for (uint64_t k = 1; k <= 3000; k++) {
            t += bb_period_next(&s, &acc);
            uint64_t want = (k * 2000000000ULL + rates[i] - 1) / rates[i];
            if (t != want) { CHECK(t == want, "rate %u mHz frame %" PRIu64 ": %" PRIu64 " want %" PRIu64, rates[i], k, t, want); break; }
        }
    }
}

static void test_validation(void)
{
    bb_settings_t s;
    bb_settings_default(&s);
    CHECK(bb_settings_validate(&s).code == 0, "defaults must be valid");
    bb_settings_t t = s; t.led_width = 10001; CHECK(bb_settings_validate(&t).code == BB_E_DATA_OUT_OF_RANGE, "5 ms limit");
    t = s; t.led_width = 10000; t.freq_mhz = 10000; CHECK(bb_settings_validate(&t).code == 0, "5 ms at 10 Hz ok");
    t = s; t.led_width = 5000; CHECK(bb_settings_validate(&t).code == BB_E_SETTINGS_CONFLICT, "duty 30%% > 25%% at 120 Hz");
    t = s; t.led_width = 4166; CHECK(bb_settings_validate(&t).code == 0, "duty 24.99%% ok");
    t = s; t.led_width = 4167; CHECK(bb_settings_validate(&t).code == BB_E_SETTINGS_CONFLICT, "duty 25.002%%");
    t = s; t.freq_mhz = 250000; t.trig_width = 7801; CHECK(bb_settings_validate(&t).code == BB_E_SETTINGS_CONFLICT, "trigger gap");
    t = s; t.freq_mhz = 250000; t.trig_width = 7800; t.led_width = 200; CHECK(bb_settings_validate(&t).code == 0, "trigger gap exact");
    t = s; t.led_delay = -16466; CHECK(bb_settings_validate(&t).code == 0, "delay -P+gap");
    t = s; t.led_delay = -16467; CHECK(bb_settings_validate(&t).code, "delay beyond");
    t = s; t.freq_mhz = 999; CHECK(bb_settings_validate(&t).code == BB_E_DATA_OUT_OF_RANGE, "1 Hz min");
    t = s; t.sync_len = 3; t.sync_bits = 8; CHECK(bb_settings_validate(&t).code == BB_E_DATA_OUT_OF_RANGE, "pattern bits beyond length");
}

static void test_crc_eeprom(void)
{
    CHECK(bb_crc16((const uint8_t *)"123456789", 9) == 0x29B1, "CRC-16/CCITT-FALSE check value");
    bb_settings_t s, r;
    bb_settings_default(&s);
    s.freq_mhz = 60000; s.led_width = 3000; s.led_on = 1;
    bb_settings_derive(&s);
    bb_ee_image_t img;
    bb_ee_pack(&img, &s);
    CHECK(bb_ee_unpack(&img, &r) == 0, "roundtrip");
    CHECK(r.freq_mhz == 60000 && r.led_width == 3000 && r.led_on == 0, "values; LED:STAT not restored");
    for (size_t i = 0; i < offsetof(bb_ee_image_t, crc) + 2; i++) {
        bb_ee_image_t bad = img;
        ((uint8_t *)&bad)[i] ^= 0x10;
        if (bb_ee_unpack(&bad, &r) != -1) { CHECK(0, "corrupt byte %zu not detected", i); break; }
        CHECK(r.freq_mhz == BB_TRIG_FREQ_DEFAULT, "defaults after corruption");
    }
    memset(&img, 0xFF, sizeof img);
    CHECK(bb_ee_unpack(&img, &r) == 1, "erased EEPROM is blank");
}

static void test_commands(void)
{
    host_reset();
    bb_cmd_init(&C, &H_S);
    expect("*IDN?", BB_IDN);
    expect("TRIG:FREQ?", "120");
    expect("trigger:frequency?", "120");
    expect(":TRIGger:FREQuency?", "120");
    expect("  TRIG:FREQ?  ", "120");
    expect("", "");
    expect("   ", "");
    expect_err("TRIGG:FREQ?", "-113,");
    expect_err("TRIG:FREQU?", "-113,");
    expect_err("TRIG:FREQ? 5", "-108,");
    expect_err("TRIG:FREQ", "-109,");
    expect_err("TRIG:FREQ abc", "-104,");
    expect_err("TRIG:FREQ 10s", "-131,");
    expect_err("TRIG:FREQ 300", "-222,\"Data out of range;TRIG:FREQ 1..250\"");
    expect_err("TRIG:STAR?", "-113,");
    expect_err("TRIG:COUN 5", "-113,");
    run("TRIG;FREQ?");                           /* two commands, neither exists */
    expect_prefix("SYST:ERR?", "-113,\"Undefined header;TRIG\"");
    expect_prefix("SYST:ERR?", "-113,\"Undefined header;FREQ?\"");
    expect_err("TRIG:FR\x01Q 5", "-102,\"Syntax error;header TRIG:FR\"");
    expect_ok("TRIG:FREQ 100");
    expect("TRIG:FREQ?", "100");
    expect_ok("TRIG:FREQ 29.97Hz");
    expect("TRIG:FREQ?", "29.97");
    expect_ok("TRIG:FREQ MAX");
    expect("TRIG:FREQ?", "250");
    expect_ok("TRIG:FREQ DEF");
    expect_ok("LED:WIDT 100.3us");
    expect("LED:WIDT?", "0.0001005");
    expect_ok("LED:WIDT 2ms");
    expect_err("LED:WIDT 5.5ms", "-222,");
    expect_err("LED:WIDT 3ms", "-221,");
    expect("LED:WIDT?", "0.002");
    expect_ok("LED:DEL -1ms");
    expect("LED:DEL?", "-0.001");
    expect_ok("LED:STAT ON");
    expect("LED:STAT?", "1");
    expect_err("LED:STAT maybe", "-224,");
    expect_ok("SYNC:PATT \"1011\"");
    expect("SYNC:PATT?", "1011");
    expect_ok("SYNC:PATT 110");
    expect("SYNC:PATT?", "110");
    expect_err("SYNC:PATT 1012", "-224,");
    expect_err("SYNC:PATT 111111111111111111111111111111111", "-222,");
    expect_err("SYNC:FLAS", "-200,");
    expect("SYST:PROT?", "1," BB_SPEC_HASH);
    expect("SYST:VERS?", "1999.0");
    expect_ok("TRIG:BURS 10");
    expect_err("TRIG:BURS 1.5", "-224,");
    expect("TRIG:STAT?", "0");
    /* the error queue holds what was reported, oldest first; errors never answer on the line */
    CHECK(!strcmp(run("BOGUS"), "") && !strcmp(run("TRIG:FREQ 999"), ""), "errors are silent");
    expect_prefix("SYST:ERR?", "-113,\"Undefined header;BOGUS\"");
    expect_prefix("SYST:ERR:NEXT?", "-222,");
    expect("SYST:ERR?", "0,\"No error\"");
    run("BOGUS");
    expect_ok("*CLS");
    expect("SYST:ERR?", "0,\"No error\"");
    for (int i = 0; i < BB_ERROR_QUEUE + 3; i++) run("BOGUS");
    for (int i = 0; i < BB_ERROR_QUEUE - 1; i++) expect_prefix("SYST:ERR?", "-113,");
    expect_prefix("SYST:ERR?", "-350,");
    expect("SYST:ERR?", "0,\"No error\"");
    /* IEEE 488.2 status: *ESR? bits per error class, read and clear; *STB? EAV/ESB/MSS */
    expect_ok("*CLS");
    expect("*ESR?", "0");
    run("BOGUS");
    run("TRIG:FREQ 999");
    run("SYST:BOGUS?");
    expect("*ESR?", "48");                       /* CME 32 + EXE 16 */
    expect("*ESR?", "0");
    expect("*STB?", "4");                        /* error queue not empty */
    expect_ok("*ESE 16");
    expect("*ESE?", "16");
    expect_ok("*SRE 32");
    run("TRIG:FREQ 999");
    expect("*STB?", "100");                      /* EAV 4 + ESB 32 + MSS 64 */
    expect_ok("*CLS");
    expect("*STB?", "0");
    expect_err("*ESE 256", "-222,");
    expect_ok("*ESE 0");
    expect_ok("*SRE 0");
    expect_ok("*CLS");
    expect_ok("*OPC");                           /* nothing pending: OPC at once */
    expect("*ESR?", "1");
    expect("*OPC?", "1");
    expect_ok("*WAI");
    expect("*TST?", "0");
    /* compound lines: one response line, ';'-separated, paths relative to the previous header */
    expect("*IDN?;*ESR?", BB_IDN ";0");
    expect("TRIG:FREQ 60;FREQ?;:LED:WIDT?", "60;0.002");
    expect("TRIG:FREQ 120;:LED:WIDT?", "0.002");
    expect("TRIG:FREQ?;LED:WIDT?", "120;0.002");  /* not TRIG:LED:WIDT: the absolute header is tried second */
    expect("TRIG:FREQ 999;FREQ?;*ESR?", "120;16");
    expect_prefix("SYST:ERR?", "-222,");
    expect("BOGUS?;*IDN?", BB_IDN);              /* a failed query has no response element */
    expect_prefix("SYST:ERR?", "-113,\"Undefined header;BOGUS?\"");
    expect("TRIG:FREQ 70;", "");
    expect("TRIG:FREQ?", "70");
    expect_err("TRIG:FREQ 80;;TRIG:FREQ 90", "-102,");
    expect("TRIG:FREQ?", "90");
    expect("*ESR?", "32");
    expect("SYNC:PATT \"1;0\";*ESR?", "16");     /* ';' inside a string is data (here bad data) */
    expect_prefix("SYST:ERR?", "-224,");
    expect_ok("TRIG:FREQ DEF");
    /* MIN|MAX|DEF query forms */
    expect("TRIG:FREQ? MAX", "250");
    expect("TRIG:FREQ? MIN;FREQ? DEF", "1;120");
    expect("LED:WIDT? MAXIMUM", "0.005");
    expect("TRIG:BURS? MAX", "1000000");
    expect_err("TRIG:FREQ? 5", "-108,");
    expect_err("*IDN? MAX", "-108,");
    /* flow control setting */
    expect("SYST:COMM:SER:PACE?", "NONE");
    expect_ok("SYST:COMMunicate:SERial:PACE XON");
    expect("SYST:COMM:SER:PACE?", "XON");
    expect_err("SYST:COMM:SER:PACE RTS", "-224,");
    expect_ok("SYST:COMM:SER:PACE NONE");
    expect("SYST:LINE?", "0");                   /* numbered by the platform's receive path */
    expect_ok("SYST:SAVE");
    CHECK(H_saves == 1 && H_saved.freq_mhz == 120000 && H_saved.burst == 10, "SYST:SAVE stores the settings");
    /* every command of the generated table is understood in its short and long form */
    for (uint8_t id = 0; id < BB_CMD_COUNT; id++) {
        char hdr[40], line[48];
        strcpy(hdr, bb_cmds[id].header);
        for (int form = 0; form < 2; form++) {
            char *p = line;
            for (char *q = hdr; *q; q++) if (form || !(*q >= 'a' && *q <= 'z')) *p++ = *q;
            *p = 0;
            if (bb_cmds[id].kind & BB_KIND_QUERY) strcat(line, "?");
            else if (id == BB_CMD_RST || id == BB_CMD_TRIG_STAR || id == BB_CMD_SYNC_FLAS || id == BB_CMD_CLS) continue;
            if (id == BB_CMD_WAI) continue;
            C.nerr = 0;
            run(line);
            CHECK(!C.nerr || C.err[0].code != BB_E_UNDEFINED_HEADER, "%s not understood", line);
        }
    }
}

/* Scheduler: simulated clock, ideal compare units. */
static int count_pulses(uint8_t ch, uint32_t *first, int max, uint32_t *widths)
{
    int n = 0;
    for (int i = 0; i < H_nedges; i++) {
        if (H_edges[i].ch != ch || !H_edges[i].level) continue;
        for (int j = i + 1; j < H_nedges; j++)
            if (H_edges[j].ch == ch) { if (n < max) { first[n] = H_edges[i].t; widths[n] = H_edges[j].t - H_edges[i].t; } break; }
        n++;
    }
    return n;
}

static uint32_t R1[20000], W1[20000], R2[20000], W2[20000];

static void test_sched(void)
{
    host_reset();
    bb_cmd_init(&C, &H_S);
    expect_ok("TRIG:BURS 7");
    expect_ok("LED:STAT ON");
    expect_ok("TRIG:STAR");
    expect_err("TRIG:STAR", "-213,");
    host_run_until(H_now + 2000000);
    CHECK(!H_S.running, "burst finished");
    int n = count_pulses(0, R1, 20000, W1);
    CHECK(n == 7, "burst of 7: %d trigger pulses", n);
    CHECK(count_pulses(1, R2, 20000, W2) == 7, "7 LED pulses");
    for (int i = 0; i < n; i++) CHECK(W1[i] == 1000 && W2[i] == 2000 && R2[i] == R1[i], "pulse %d", i);
    expect("TRIG:COUN?", "7");

    /* flash pattern over whole frames, SYNC:HOLD frames per bit */
    host_reset();
    bb_cmd_init(&C, &H_S);
    expect_ok("SYNC:PATT 10110");
    expect_ok("SYNC:HOLD 2");
    expect_ok("TRIG:STAR");
    host_run_until(H_now + 100000);
    expect_ok("SYNC:FLAS");
    host_run_until(H_now + 600000);
    expect_ok("TRIG:STOP");
    host_run_until(H_now + 100000);
    CHECK(!H_S.running, "stopped");
    n = count_pulses(0, R1, 20000, W1);
    int m = count_pulses(1, R2, 20000, W2);
    CHECK(m == 6, "3 one-bits x 2 frames = %d LED pulses", m);
    uint32_t f0 = H_S.flash_start_frame - 1;   /* 0-based frame of the first pattern bit */
    const char *pat = "1100111100";
    int j = 0;
    for (int k = 0; k < n; k++) {
        int want = (k >= (int)f0 && k < (int)f0 + 10) ? pat[k - f0] == '1' : 0;
        int have = j < m && R2[j] == R1[k];
        if (have) j++;
        CHECK(have == want, "frame %d LED %d want %d", k, have, want);
    }

    /* random settings changes while running: hard limits hold for every pulse */
    srand(1);
    host_reset();
    bb_cmd_init(&C, &H_S);
    expect_ok("LED:STAT ON");
    expect_ok("TRIG:STAR");
    char line[64];
    for (int step = 0; step < 3000; step++) {
        switch (rand() % 5) {
        case 0: snprintf(line, sizeof line, "TRIG:FREQ %d", 1 + rand() % 250); break;
        case 1: snprintf(line, sizeof line, "LED:WIDT %dus", 100 + rand() % 5000); break;
        case 2: snprintf(line, sizeof line, "LED:DEL %dus", -5000 + rand() % 15000); break;
        case 3: snprintf(line, sizeof line, "LED:DUTY %g", 0.001 + (rand() % 500) / 1000.0); break;
        default: snprintf(line, sizeof line, "TRIG:WIDT %dus", 50 + rand() % 3000); break;
        }
        run(line);
        host_run_until(H_now + (uint32_t)(rand() % 40000));
        if (H_nedges > H_MAX_EDGES - 100) break;
    }
    m = count_pulses(1, R2, 20000, W2);
    CHECK(m > 100, "LED pulses %d", m);
    for (int i = 0; i + 1 < m && i < 20000; i++) {
        CHECK(W2[i] <= 10000, "LED pulse %d width %u > 5 ms", i, W2[i]);
        CHECK(R2[i + 1] - (R2[i] + W2[i]) >= BB_MIN_EDGE_GAP_TICKS, "LED gap %d", i);
        CHECK((uint64_t)W2[i] * 1000 <= (uint64_t)BB_LED_DUTY_MAX * (R2[i + 1] - R2[i]), "LED duty above 50%% at %d", i);
    }
    for (int i = 1; i < H_nedges; i++) CHECK(bb_tdiff(H_edges[i].t, H_edges[i - 1].t) >= 0, "edges in time order");
}

int main(void)
{
    test_numbers();
    test_ticks();
    test_validation();
    test_crc_eeprom();
    test_commands();
    test_sched();
    if (failures) { fprintf(stderr, "unit tests: %d failure(s)\n", failures); return 1; }
    return 0;
}
