# bubblebox firmware: `make` builds the ELF and the simulator, `make test` runs the host unit tests and a
# bounded libFuzzer run of the command parser. Quiet on success, incremental.
MCU        ?= atmega328p
F_CPU      ?= 16000000UL
PYTHON     ?= $(firstword $(wildcard ../.venv/bin/python) python3)
FUZZ_SECONDS ?= 30
B          := build
AVR_CC     ?= avr-gcc
CC         ?= gcc
CLANG      ?= $(shell command -v clang-14 || command -v clang)
Q          := @

PORTABLE   := src/bb_num.c src/bb_settings.c src/bb_sched.c src/bb_cmd.c
HEADERS    := $(wildcard src/*.h)
GENERATED  := src/bb_protocol.h ../bubblebox_ctrl/trigger/protocol.py

AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror -Wno-type-limits -ffunction-sections \
              -fdata-sections -I/usr/include/simavr/avr -Isrc
AVR_LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections -Wl,--undefined=_mmcu,--section-start=.mmcu=0x910000
HOST_CFLAGS := -O1 -g -std=gnu11 -Wall -Wextra -Werror -fsanitize=address,undefined -fno-sanitize-recover=all -Isrc -Itests
SIM_CFLAGS := -O2 -std=gnu11 -Wall -Wextra -Werror -I/usr/include/simavr -I/usr/include/simavr/parts
SIM_LIBS   := -lsimavr -lutil

.PHONY: all test unit fuzz clean gen
all: $(B)/bubblebox.elf $(B)/bubblebox.hex sim/bbsim

gen: $(GENERATED)
$(GENERATED) &: protocol.toml gen_protocol.py
	$(Q)$(PYTHON) gen_protocol.py

$(B)/bubblebox.elf: src/main.c $(PORTABLE) $(HEADERS) | $(B)
	$(Q)$(AVR_CC) $(AVR_CFLAGS) $(AVR_LDFLAGS) -o $@ src/main.c $(PORTABLE)

$(B)/bubblebox.hex: $(B)/bubblebox.elf
	$(Q)avr-objcopy -O ihex -R .eeprom -R .mmcu $< $@

sim/bbsim: sim/bbsim.c | $(B)
	$(Q)$(CC) $(SIM_CFLAGS) -o $@ $< $(SIM_LIBS)

$(B)/unit_tests: tests/unit_tests.c tests/host_plat.c $(PORTABLE) $(HEADERS) | $(B)
	$(Q)$(CC) $(HOST_CFLAGS) -o $@ tests/unit_tests.c tests/host_plat.c $(PORTABLE)

$(B)/fuzz_cmd: fuzz/fuzz_cmd.c tests/host_plat.c $(PORTABLE) $(HEADERS) | $(B)
	$(Q)$(CLANG) -O1 -g -std=gnu11 -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -Isrc -Itests \
	    -o $@ fuzz/fuzz_cmd.c tests/host_plat.c $(PORTABLE)

unit: $(B)/unit_tests
	$(Q)$(B)/unit_tests

fuzz: $(B)/fuzz_cmd
	$(Q)mkdir -p $(B)/fuzz-corpus
	$(Q)$(B)/fuzz_cmd -max_total_time=$(FUZZ_SECONDS) -max_len=300 -dict=fuzz/commands.dict \
	    -print_final_stats=0 $(B)/fuzz-corpus fuzz/seeds > $(B)/fuzz.log 2>&1 \
	  || { tail -40 $(B)/fuzz.log; echo "fuzz: crash, see firmware/$(B)/fuzz.log"; exit 1; }

test: unit fuzz

$(B):
	$(Q)mkdir -p $@

clean:
	rm -rf $(B) sim/bbsim
