/* Flash-resident constant tables and strings (BB_PSTR) on the AVR, plain memory on the host (unit tests, fuzzer). */
#ifndef BB_PGM_H
#define BB_PGM_H
#ifdef __AVR__
#include <avr/pgmspace.h>
#define BB_PROGMEM PROGMEM
#define bb_pgm_u8(p) pgm_read_byte(p)
#define bb_pgm_i16(p) ((int16_t)pgm_read_word(p))
#define bb_pgm_ptr(p) ((const char *)pgm_read_word(p))
#define bb_pgm_i32(p) ((int32_t)pgm_read_dword(p))
#define bb_strlcpy_P(d, s, n) strlcpy_P((d), (s), (n))
#define BB_PSTR(s) PSTR(s)
#define bb_strcat_P(d, s) strcat_P((d), (s))
#else
#include <string.h>
#define BB_PROGMEM
#define bb_pgm_u8(p) (*(const uint8_t *)(p))
#define bb_pgm_i16(p) (*(const int16_t *)(p))
#define bb_pgm_ptr(p) (*(const char *const *)(p))
#define bb_pgm_i32(p) (*(const int32_t *)(p))
static inline void bb_strlcpy_P(char *d, const char *s, size_t n) { strncpy(d, s, n - 1); d[n - 1] = 0; }
#define BB_PSTR(s) (s)
#define bb_strcat_P(d, s) strcat((d), (s))
#endif
#endif
