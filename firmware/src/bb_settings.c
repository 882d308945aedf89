#include "bb_settings.h"
#include "bb_pgm.h"
#include <stddef.h>
#include <string.h>

#define TICKS_X1000 (BB_TICKS_PER_S * 1000UL)   /* 2e9: ticks per second in millihertz units */

void bb_settings_default(bb_settings_t *s)
{
    memset(s, 0, sizeof *s);
#define BB_DEFAULT(cmd, f, def, lo, hi, name) s->f = def;
    BB_SETTING_FIELDS(BB_DEFAULT)
#undef BB_DEFAULT
    s->sync_bits = BB_SYNC_PATT_DEFAULT;
    s->sync_len = BB_SYNC_PATT_DEFAULT_LEN;
    bb_settings_derive(s);
}

void bb_settings_derive(bb_settings_t *s)
{
    if (s->freq_mhz == 0) { s->period_q = 0; s->period_r = 0; return; }
    s->period_q = TICKS_X1000 / s->freq_mhz;
    s->period_r = TICKS_X1000 % s->freq_mhz;
}

#define RANGE(v, lo, hi) ((int64_t)(v) >= (int64_t)(lo) && (int64_t)(v) <= (int64_t)(hi))

bb_check_t bb_settings_validate(bb_settings_t *s)
{
    bb_check_t c = {0, 0};
    /* each field in its range (the table is generated from protocol.toml), then the rules between them */
#define BB_RANGE(cmd, f, def, lo, hi, name) \
    if (!RANGE(s->f, lo, hi)) { c.code = BB_E_DATA_OUT_OF_RANGE; c.detail = BB_PSTR(name); return c; }
    BB_SETTING_FIELDS(BB_RANGE)
#undef BB_RANGE
    if (s->led_width > BB_LED_WIDTH_ABS_MAX_TICKS) { c.code = BB_E_DATA_OUT_OF_RANGE; c.detail = BB_PSTR("LED:WIDT"); return c; }
    if (!RANGE(s->sync_len, BB_SYNC_PATT_MIN, BB_SYNC_PATT_MAX) || (s->sync_len < 32 && (s->sync_bits >> s->sync_len))) { c.code = BB_E_DATA_OUT_OF_RANGE; c.detail = BB_PSTR("SYNC:PATT"); return c; }
    bb_settings_derive(s);
    int32_t p = (int32_t)s->period_q;   /* shortest frame period in ticks */
    c.code = BB_E_SETTINGS_CONFLICT;
    if ((int32_t)s->trig_width + BB_MIN_EDGE_GAP_TICKS > p) { c.detail = BB_PSTR("TRIG:WIDT + min gap > period"); return c; }
    if ((int32_t)s->led_width + BB_MIN_EDGE_GAP_TICKS > p) { c.detail = BB_PSTR("LED:WIDT + min gap > period"); return c; }
    /* duty: width / period <= duty_pm / 1000, in integers (width <= 1e4, duty <= 500, p <= 2e6: no overflow) */
    if ((uint32_t)s->led_width * 1000UL > (uint32_t)s->duty_pm * (uint32_t)p) { c.detail = BB_PSTR("LED:WIDT * TRIG:FREQ > LED:DUTY"); return c; }
    if (s->led_delay < BB_MIN_EDGE_GAP_TICKS - p || s->led_delay > p - BB_MIN_EDGE_GAP_TICKS) { c.detail = BB_PSTR("|LED:DEL| > period - min gap"); return c; }
    c.code = 0;
    return c;
}

uint32_t bb_period_acc_init(const bb_settings_t *s) { return s->freq_mhz - 1; }

uint32_t bb_period_next(const bb_settings_t *s, uint32_t *acc)
{
    uint32_t t = s->period_q;
    *acc += s->period_r;
    if (*acc >= s->freq_mhz) { *acc -= s->freq_mhz; t++; }
    return t;
}

uint16_t bb_crc16(const uint8_t *p, uint16_t n)
{
    uint16_t crc = 0xFFFF;
    while (n--) {
        crc ^= (uint16_t)(*p++) << 8;
        for (uint8_t i = 0; i < 8; i++) crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
    return crc;
}

void bb_ee_pack(bb_ee_image_t *img, const bb_settings_t *s)
{
    memset(img, 0, sizeof *img);
    img->magic = BB_EE_MAGIC;
    img->version = BB_PROTO_VERSION;
    img->size = sizeof(bb_settings_t);
    img->s = *s;
    img->s.led_on = 0;
    img->crc = bb_crc16((const uint8_t *)img, (uint16_t)offsetof(bb_ee_image_t, crc));
}

int bb_ee_unpack(const bb_ee_image_t *img, bb_settings_t *s)
{
    const uint8_t *b = (const uint8_t *)img;
    uint8_t blank = 1;
    for (uint16_t i = 0; i < sizeof *img; i++) if (b[i] != 0xFF) { blank = 0; break; }
    bb_settings_default(s);
    if (blank) return 1;
    if (img->magic != BB_EE_MAGIC || img->size != sizeof(bb_settings_t) ||
        img->crc != bb_crc16(b, (uint16_t)offsetof(bb_ee_image_t, crc)))
        return -1;
    bb_settings_t t = img->s;
    t.led_on = 0;
    if (bb_settings_validate(&t).code) return -1;
    *s = t;
    return 0;
}
