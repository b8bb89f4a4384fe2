cmake_minimum_required(VERSION 3.16)
project(greedygp_rt VERSION 0.1.0 LANGUAGES C)

# greedygp_rt: real-time prediction from greedygp model files. See README.md.
option(GGRT_WERROR "Treat compiler warnings as errors" ON)
option(GGRT_BUILD_TESTS "Build the ctest tests" ON)
option(GGRT_SANITIZE_TESTS "Also build the tests with -fsanitize=address,undefined" ON)
option(GGRT_BUILD_BENCH "Build the latency benchmark program" ON)
option(GGRT_FUZZ "Build the fuzz harness for long campaigns (libFuzzer with clang, else the standalone mutation loop)" OFF)
set(GGRT_FUZZ_SECONDS 20 CACHE STRING "Seconds (wall clock) of the short fuzz campaign run by ctest (0: none)")

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_C_STANDARD 11)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)

include(CheckCCompilerFlag)
set(GGRT_FLAGS "")
if(CMAKE_C_COMPILER_ID MATCHES "GNU|Clang")
  list(APPEND GGRT_FLAGS -Wall -Wextra -Wpedantic -Wshadow -Wconversion -Wno-sign-conversion)
  # fused multiply-adds (ISO C mode turns contraction off by default in GCC)
  list(APPEND GGRT_FLAGS -ffp-contract=fast)
  if(GGRT_WERROR)
    list(APPEND GGRT_FLAGS -Werror)
  endif()
  if(CMAKE_C_COMPILER_ID MATCHES "Clang")
    # "loop not vectorized" notes for omp simd loops in unoptimised/sanitized builds
    list(APPEND GGRT_FLAGS -Wno-pass-failed)
  endif()
  string(REPLACE "-O2" "-O3" CMAKE_C_FLAGS_RELEASE "${CMAKE_C_FLAGS_RELEASE}")
  string(REPLACE "-O2" "-O3" CMAKE_C_FLAGS_RELWITHDEBINFO "${CMAKE_C_FLAGS_RELWITHDEBINFO}")
endif()
check_c_compiler_flag(-fopenmp-simd GGRT_HAS_OMP_SIMD)
set(GGRT_DEFS "")
if(GGRT_HAS_OMP_SIMD)
  list(APPEND GGRT_FLAGS -fopenmp-simd)
  list(APPEND GGRT_DEFS GGRT_HAVE_OMP_SIMD=1)
endif()
find_library(GGRT_LIBM m)
# the worker pool (src/ggrt_pool.c) uses pthreads
set(THREADS_PREFER_PTHREAD_FLAG ON)
find_package(Threads REQUIRED)
set(GGRT_SOURCES src/greedygp_rt.c src/greedygp_rt_online.c src/greedygp_rt_shared.c
  src/ggrt_pool.c)

function(ggrt_library name type)
  add_library(${name} ${type} ${GGRT_SOURCES} include/greedygp_rt.h)
  target_include_directories(${name} PUBLIC
    $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:include>)
  target_compile_options(${name} PRIVATE ${GGRT_FLAGS})
  target_compile_definitions(${name} PRIVATE ${GGRT_DEFS})
  if(GGRT_LIBM)
    target_link_libraries(${name} PUBLIC ${GGRT_LIBM})
  endif()
  target_link_libraries(${name} PUBLIC Threads::Threads)
endfunction()

# The fuzz harness (the predictor's, the online model's and the shared model's
# loaders) with the standalone driver (no libFuzzer needed), sanitized when the
# compiler supports ASan + UBSan.
function(ggrt_fuzz_standalone name)
  add_executable(${name} fuzz/fuzz_load.c fuzz/fuzz_main.c ${GGRT_SOURCES})
  target_include_directories(${name} PRIVATE include tests)
  target_compile_options(${name} PRIVATE ${GGRT_FLAGS})
  target_compile_definitions(${name} PRIVATE ${GGRT_DEFS})
  target_link_libraries(${name} PRIVATE ${GGRT_LIBM} Threads::Threads)
  set(CMAKE_REQUIRED_LINK_OPTIONS -fsanitize=address,undefined)
  check_c_compiler_flag(-fsanitize=address,undefined GGRT_FUZZ_HAS_SANITIZERS)
  unset(CMAKE_REQUIRED_LINK_OPTIONS)
  if(GGRT_FUZZ_HAS_SANITIZERS)
    set(SAN -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
    target_compile_options(${name} PRIVATE ${SAN} -O1 -g)
    target_link_options(${name} PRIVATE ${SAN})
  endif()
endfunction()

# The library: static by default, shared with -DBUILD_SHARED_LIBS=ON.
if(BUILD_SHARED_LIBS)
  ggrt_library(greedygp_rt SHARED)
  target_compile_definitions(greedygp_rt PRIVATE GGRT_BUILD_SHARED=1)
  set_target_properties(greedygp_rt PROPERTIES C_VISIBILITY_PRESET hidden
    VERSION ${PROJECT_VERSION} SOVERSION ${PROJECT_VERSION_MAJOR})
else()
  ggrt_library(greedygp_rt STATIC)
  set_target_properties(greedygp_rt PROPERTIES POSITION_INDEPENDENT_CODE ON)
endif()
add_library(greedygp_rt::greedygp_rt ALIAS greedygp_rt)

include(GNUInstallDirs)
install(TARGETS greedygp_rt EXPORT greedygp_rtTargets
  ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR} LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(FILES include/greedygp_rt.h include/greedygp_rt_shared.h include/greedygp_rt_online.h
  include/greedygp_rt_pool.h DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(EXPORT greedygp_rtTargets NAMESPACE greedygp_rt::
  DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/greedygp_rt FILE greedygp_rtTargets.cmake)
# the package config finds Threads (a public dependency) before the targets
file(WRITE ${CMAKE_CURRENT_BINARY_DIR}/greedygp_rtConfig.cmake
  "include(CMakeFindDependencyMacro)\nset(THREADS_PREFER_PTHREAD_FLAG ON)\n"
  "find_dependency(Threads)\ninclude(\"\${CMAKE_CURRENT_LIST_DIR}/greedygp_rtTargets.cmake\")\n")
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/greedygp_rtConfig.cmake
  DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/greedygp_rt)

if(GGRT_BUILD_BENCH)
  add_executable(ggrt_bench bench/ggrt_bench.c)
  target_link_libraries(ggrt_bench PRIVATE greedygp_rt)
  target_compile_options(ggrt_bench PRIVATE ${GGRT_FLAGS})
endif()

if(GGRT_BUILD_TESTS)
  enable_testing()
  set(GGRT_TESTS test_predict test_corpus test_pool)
  foreach(t ${GGRT_TESTS})
    add_executable(${t} tests/${t}.c)
    target_link_libraries(${t} PRIVATE greedygp_rt)
    target_compile_options(${t} PRIVATE ${GGRT_FLAGS})
    add_test(NAME ${t} COMMAND ${t} WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
  endforeach()

  # no allocation / no system call after load (Linux, GNU-style linker)
  if(CMAKE_SYSTEM_NAME STREQUAL "Linux")
    add_executable(test_realtime_guarantees tests/test_realtime_guarantees.c src/greedygp_rt.c)
    target_include_directories(test_realtime_guarantees PRIVATE include)
    target_compile_options(test_realtime_guarantees PRIVATE ${GGRT_FLAGS})
    target_compile_definitions(test_realtime_guarantees PRIVATE ${GGRT_DEFS})
    target_link_libraries(test_realtime_guarantees PRIVATE ${GGRT_LIBM}
      -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=free)
    set_target_properties(test_realtime_guarantees PROPERTIES C_EXTENSIONS ON)
    add_test(NAME test_realtime_guarantees COMMAND test_realtime_guarantees)
    # pooled predictions allocate nothing after the pool is created
    add_executable(test_pool_no_allocation tests/test_pool.c ${GGRT_SOURCES})
    target_include_directories(test_pool_no_allocation PRIVATE include)
    target_compile_options(test_pool_no_allocation PRIVATE ${GGRT_FLAGS})
    target_compile_definitions(test_pool_no_allocation PRIVATE ${GGRT_DEFS} GGRT_TEST_WRAP_MALLOC=1)
    target_link_libraries(test_pool_no_allocation PRIVATE ${GGRT_LIBM} Threads::Threads
      -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,--wrap=free)
    add_test(NAME test_pool_no_allocation COMMAND test_pool_no_allocation quick)
    # what the fuzz harness found in the shared loader, malloc wrapped to see the
    # largest request
    add_executable(test_fuzz_findings tests/test_fuzz_findings.c ${GGRT_SOURCES})
    target_include_directories(test_fuzz_findings PRIVATE include tests)
    target_compile_options(test_fuzz_findings PRIVATE ${GGRT_FLAGS})
    target_compile_definitions(test_fuzz_findings PRIVATE ${GGRT_DEFS})
    target_link_libraries(test_fuzz_findings PRIVATE ${GGRT_LIBM} Threads::Threads
      -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc)
    add_test(NAME test_fuzz_findings COMMAND test_fuzz_findings)
  endif()

  # the online model: ggrt_online_clone and the all-or-nothing update, from the
  # library's sources with the test hook ggrt_online_test_hold (GGRT_TEST_HOOKS)
  add_executable(test_online tests/test_online.c ${GGRT_SOURCES})
  target_include_directories(test_online PRIVATE include tests)
  target_compile_options(test_online PRIVATE ${GGRT_FLAGS})
  target_compile_definitions(test_online PRIVATE ${GGRT_DEFS} GGRT_TEST_HOOKS=1)
  target_link_libraries(test_online PRIVATE ${GGRT_LIBM} Threads::Threads)
  add_test(NAME test_online COMMAND test_online)

  # the same tests with the library itself compiled under ASan + UBSan
  if(GGRT_SANITIZE_TESTS)
    set(CMAKE_REQUIRED_LINK_OPTIONS -fsanitize=address,undefined)
    check_c_compiler_flag(-fsanitize=address,undefined GGRT_HAS_SANITIZERS)
    unset(CMAKE_REQUIRED_LINK_OPTIONS)
    if(GGRT_HAS_SANITIZERS)
      set(SAN -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
      foreach(t ${GGRT_TESTS})
        add_executable(${t}_sanitized tests/${t}.c ${GGRT_SOURCES})
        target_include_directories(${t}_sanitized PRIVATE include)
        target_compile_options(${t}_sanitized PRIVATE ${GGRT_FLAGS} ${SAN} -O1 -g)
        target_compile_definitions(${t}_sanitized PRIVATE ${GGRT_DEFS})
        target_link_options(${t}_sanitized PRIVATE ${SAN})
        target_link_libraries(${t}_sanitized PRIVATE ${GGRT_LIBM} Threads::Threads)
        add_test(NAME ${t}_sanitized COMMAND ${t}_sanitized quick
          WORKING_DIRECTORY ${CMAKE_CURRENT_BINARY_DIR})
      endforeach()
      add_executable(test_online_sanitized tests/test_online.c ${GGRT_SOURCES})
      target_include_directories(test_online_sanitized PRIVATE include tests)
      target_compile_options(test_online_sanitized PRIVATE ${GGRT_FLAGS} ${SAN} -O1 -g)
      target_compile_definitions(test_online_sanitized PRIVATE ${GGRT_DEFS} GGRT_TEST_HOOKS=1)
      target_link_options(test_online_sanitized PRIVATE ${SAN})
      target_link_libraries(test_online_sanitized PRIVATE ${GGRT_LIBM} Threads::Threads)
      add_test(NAME test_online_sanitized COMMAND test_online_sanitized quick)
    else()
      message(STATUS "greedygp_rt: sanitizers unavailable, sanitized tests skipped")
    endif()
  endif()

  # a short fuzz campaign (any compiler: the standalone seeded mutation loop of
  # fuzz/fuzz_main.c), under ASan + UBSan when the compiler has them
  if(GGRT_FUZZ_SECONDS GREATER 0 AND NOT (GGRT_FUZZ AND CMAKE_C_COMPILER_ID MATCHES "Clang"))
    ggrt_fuzz_standalone(fuzz_load_standalone)
    add_test(NAME fuzz_load_short COMMAND fuzz_load_standalone -seed=1
      -max_total_time=${GGRT_FUZZ_SECONDS})
    set_tests_properties(fuzz_load_short PROPERTIES TIMEOUT 600)
  endif()
endif()

if(GGRT_FUZZ)
  if(CMAKE_C_COMPILER_ID MATCHES "Clang")
    set(FUZZ -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -g -O1)
    add_executable(fuzz_load fuzz/fuzz_load.c ${GGRT_SOURCES})
    target_include_directories(fuzz_load PRIVATE include)
    target_compile_options(fuzz_load PRIVATE ${FUZZ} ${GGRT_FLAGS})
    target_compile_definitions(fuzz_load PRIVATE ${GGRT_DEFS})
    target_link_options(fuzz_load PRIVATE ${FUZZ})
    target_link_libraries(fuzz_load PRIVATE ${GGRT_LIBM} Threads::Threads)
  elseif(NOT TARGET fuzz_load_standalone)
    ggrt_fuzz_standalone(fuzz_load_standalone)
  endif()
  add_executable(make_seeds fuzz/make_seeds.c)
  target_include_directories(make_seeds PRIVATE include tests)
  target_link_libraries(make_seeds PRIVATE ${GGRT_LIBM})
endif()
