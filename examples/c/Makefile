# Builds the C example and the C++ header unit against an installed C API:
#   packaging/install.sh PREFIX && make -C examples/c PKG_CONFIG_PATH=PREFIX/lib/pkgconfig
# SANITIZE=1 adds AddressSanitizer/LeakSanitizer.
CC ?= cc
CXX ?= c++
PKG_CONFIG ?= pkg-config
OUT ?= build
CFLAGS_OGS := $(shell $(PKG_CONFIG) --cflags opengs_slam)
LIBS_OGS := $(shell $(PKG_CONFIG) --libs opengs_slam)
WARN := -Wall -Wextra -Werror
ifeq ($(SANITIZE),1)
SAN := -fsanitize=address -fno-omit-frame-pointer
endif

all: $(OUT)/run_sequence $(OUT)/header_check

$(OUT)/run_sequence: run_sequence.c
	@mkdir -p $(OUT)
	$(CC) -std=c11 $(WARN) -O1 -g $(SAN) $(CFLAGS_OGS) $< -o $@ $(LIBS_OGS) -lm

$(OUT)/header_check: header_check.cpp
	@mkdir -p $(OUT)
	$(CXX) -std=c++17 $(WARN) -O1 -g $(SAN) $(CFLAGS_OGS) $< -o $@ $(LIBS_OGS)

clean:
	rm -rf $(OUT)

.PHONY: all clean
