mod placeholder_until_tests_land {}
mod distributed;
