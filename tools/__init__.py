"""vismem.tools"""
