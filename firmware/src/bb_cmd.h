/* Command layer: one input line of `;`-separated commands -> at most one response line. Portable C (host unit
 * tests, libFuzzer, AVR). Setting commands are silent; errors go to the error queue only (SYST:ERR?) and set
 * their bit of the standard event status register (IEEE 488.2). */
#ifndef BB_CMD_H
#define BB_CMD_H
#include <stddef.h>
#include <stdint.h>
#include "bb_sched.h"

#define BB_UNIT_REPLY_MAX 80        /* one query's response */
#define BB_DETAIL_MAX 32

typedef struct { int16_t code; char detail[BB_DETAIL_MAX]; } bb_err_t;

typedef struct {
    bb_sched_t *sched;
    uint8_t events;                 /* SYST:EVEN */
    uint8_t pace;                   /* SYST:COMM:SER:PACE XON */
    uint8_t esr, ese, sre;          /* *ESR?, *ESE, *SRE */
    uint8_t opc_armed;              /* *OPC given: set ESR OPC once nothing is pending */
    uint8_t nerr;
    uint32_t line_no;               /* number of the line being executed (SYST:LINE?) */
    bb_err_t err[BB_ERROR_QUEUE];
} bb_cmd_t;

void bb_cmd_init(bb_cmd_t *c, bb_sched_t *s);
/* Execute one line (terminator removed, NUL-terminated, may be modified). The responses of its queries go out
 * through bb_plat_write(), separated by ';' and ended by one '\n'. Returns the number of responses. */
uint8_t bb_cmd_line(bb_cmd_t *c, char *line);
/* Queue an error and set its event status bit (also used by the platform: -500 at boot, -363 for lost input,
 * -310 late edge, -315 EEPROM). */
void bb_cmd_push_error(bb_cmd_t *c, int16_t code, const char *detail);
/* The main loop's poll: sets ESR OPC after *OPC once nothing is pending. */
void bb_cmd_poll(bb_cmd_t *c);

/* Platform hooks (AVR: main.c; host: tests and fuzzer). */
void bb_plat_lock(void);
void bb_plat_unlock(void);
uint32_t bb_plat_now(void);          /* extended timer, ticks */
void bb_plat_start(void);            /* bb_sched_start() + arm the outputs, interrupts handled inside */
int16_t bb_plat_save(const bb_settings_t *s);   /* 0 or -320 */
void bb_plat_wait_opc(void);         /* block until pending settings applied / stop completed */
uint8_t bb_plat_selftest(void);      /* *TST? bits: 1 timer, 4 EEPROM */
void bb_plat_write(const char *s);   /* response text */

#endif
