/* Settings of the trigger/LED box, their validation and the tick arithmetic. Portable C (host-tested). */
#ifndef BB_SETTINGS_H
#define BB_SETTINGS_H
#include <stdint.h>
#include "bb_protocol.h"

typedef struct {
    uint32_t freq_mhz;     /* frame rate, millihertz */
    uint32_t trig_width;   /* ticks (0.5 us) */
    int32_t led_delay;     /* ticks, relative to the trigger rising edge */
    uint32_t led_width;    /* ticks */
    uint32_t burst;        /* 0 = free run */
    uint32_t sync_bits;    /* bit i = pattern bit i (first bit = bit 0) */
    uint16_t duty_pm;      /* maximum LED duty cycle, per mille */
    uint8_t sync_len;
    uint8_t sync_hold;     /* frames per pattern bit */
    uint8_t led_on;        /* LED:STAT (not saved: always OFF at boot) */
    uint8_t pad[3];
    /* derived by bb_settings_derive(): period = q ticks + r/freq_mhz fractional ticks */
    uint32_t period_q, period_r;
} bb_settings_t;

/* Validation result: 0 or an SCPI error code, plus a short detail for the error message (in flash). */
typedef struct { int16_t code; const char *detail; } bb_check_t;

void bb_settings_default(bb_settings_t *s);
void bb_settings_derive(bb_settings_t *s);
/* Full check (ranges and combinations); derives period_q/period_r. */
bb_check_t bb_settings_validate(bb_settings_t *s);

/* Fractional-tick accumulator: ticks of the next frame period; *acc in [0, freq_mhz). Start with
 * bb_period_acc_init(). 120 Hz gives 16667, 16667, 16666, ... (frame k starts at ceil(k * 2e6 / 120) ticks). */
uint32_t bb_period_acc_init(const bb_settings_t *s);
uint32_t bb_period_next(const bb_settings_t *s, uint32_t *acc);

/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF). */
uint16_t bb_crc16(const uint8_t *p, uint16_t n);

/* EEPROM image: magic, version, saved fields, CRC over everything before it. */
#define BB_EE_MAGIC 0xBB01u
typedef struct {
    uint16_t magic;
    uint8_t version, size;
    bb_settings_t s;
    uint16_t crc;
} bb_ee_image_t;
void bb_ee_pack(bb_ee_image_t *img, const bb_settings_t *s);
/* 0 ok, 1 blank (erased), -1 corrupt (bad magic/CRC/size or invalid settings); *s gets defaults unless ok */
int bb_ee_unpack(const bb_ee_image_t *img, bb_settings_t *s);

#endif
